<?xml version="1.0" encoding="UTF-8"?>
<!-- The paper's 1420 m on-ramp (highway-env ends = [220, 100, 100, 1000]), mirrored to SUMO's y-up axes.
     x is the longitudinal coordinate of the main road. The thin node shapes keep netconvert from cutting
     the edges at the junctions, so that every section keeps its exact length. -->
<nodes>
    <node id="main_start" x="0" y="0" type="priority"/>
    <node id="merge_start" x="320" y="0" type="priority" shape="320.0,0.0 320.0,-8.0 320.1,-8.0 320.1,0.0"/>
    <node id="merge_end" x="420" y="0" type="priority" shape="420.0,0.0 420.0,-8.0 420.1,-8.0 420.1,0.0"/>
    <node id="main_end" x="1420" y="0" type="priority"/>
    <node id="ramp_start" x="0" y="-10.5" type="priority"/>
    <node id="ramp_bend" x="220" y="-10.5" type="priority" shape="220.0,-10.5 220.0,-14.5 220.1,-14.5 220.1,-10.5"/>
</nodes>
