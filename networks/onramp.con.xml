<?xml version="1.0" encoding="UTF-8"?>
<!-- Explicit connections: the ramp feeds only the acceleration lane, which has no successor
     (its end at x = 420 is a dead end: a car must change into the main lane before it). -->
<connections>
    <connection from="main_in" to="merge" fromLane="0" toLane="1"/>
    <connection from="ramp_merge" to="merge" fromLane="0" toLane="0"/>
    <connection from="merge" to="main_out" fromLane="1" toLane="0"/>
    <connection from="ramp_in" to="ramp_merge" fromLane="0" toLane="0"/>
</connections>
