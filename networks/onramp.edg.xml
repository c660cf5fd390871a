<?xml version="1.0" encoding="UTF-8"?>
<!-- Lanes are 4 m wide and spread to the right of each edge's line, so lane centres sit 2 m below it:
     main lane centre y = -2, acceleration lane centre y = -6, straight ramp centre y = -12.5. -->
<edges>
    <edge id="main_in" from="main_start" to="merge_start" numLanes="1" speed="30" width="4"
          shape="0,0 320,0"/>
    <!-- lane 0 (rightmost) is the acceleration lane, which ends at x = 420; lane 1 is the main lane -->
    <edge id="merge" from="merge_start" to="merge_end" numLanes="2" speed="30" width="4"
          shape="320,0 420,0"/>
    <edge id="main_out" from="merge_end" to="main_end" numLanes="1" speed="30" width="4"
          shape="420,0 1420,0"/>
    <edge id="ramp_in" from="ramp_start" to="ramp_bend" numLanes="1" speed="30" width="4"
          shape="0,-10.5 220,-10.5"/>
    <!-- converging section: y(s) = -7.25 - 3.25 cos(pi s / 100), tangent to both neighbours -->
    <edge id="ramp_merge" from="ramp_bend" to="merge_start" numLanes="1" speed="30" width="4"
          shape="220.00,-10.5000 222.00,-10.4936 224.00,-10.4744 226.00,-10.4424 228.00,-10.3979 230.00,-10.3409 232.00,-10.2718 234.00,-10.1907 236.00,-10.0980 238.00,-9.9941 240.00,-9.8793 242.00,-9.7542 244.00,-9.6191 246.00,-9.4748 248.00,-9.3216 250.00,-9.1603 252.00,-8.9914 254.00,-8.8157 256.00,-8.6338 258.00,-8.4464 260.00,-8.2543 262.00,-8.0582 264.00,-7.8590 266.00,-7.6573 268.00,-7.4541 270.00,-7.2500 272.00,-7.0459 274.00,-6.8427 276.00,-6.6410 278.00,-6.4418 280.00,-6.2457 282.00,-6.0536 284.00,-5.8662 286.00,-5.6843 288.00,-5.5086 290.00,-5.3397 292.00,-5.1784 294.00,-5.0252 296.00,-4.8809 298.00,-4.7458 300.00,-4.6207 302.00,-4.5059 304.00,-4.4020 306.00,-4.3093 308.00,-4.2282 310.00,-4.1591 312.00,-4.1021 314.00,-4.0576 316.00,-4.0256 318.00,-4.0064 320.00,-4.0000"/>
</edges>
