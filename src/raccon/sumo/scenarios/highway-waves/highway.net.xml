<?xml version="1.0" encoding="UTF-8"?>


<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,4000.00,0.00" origBoundary="0.00,0.00,4000.00,0.00" projParameter="!"/>

    <edge id=":zone_in_0" function="internal">
        <lane id=":zone_in_0_0" index="0" speed="20.83" length="0.10" shape="1500.00,-1.60 1500.00,-1.60"/>
    </edge>
    <edge id=":zone_out_0" function="internal">
        <lane id=":zone_out_0_0" index="0" speed="20.83" length="0.10" shape="2000.00,-1.60 2000.00,-1.60"/>
    </edge>

    <edge id="downstream" from="zone_out" to="end" priority="-1">
        <lane id="downstream_0" index="0" speed="33.33" length="2000.00" shape="2000.00,-1.60 4000.00,-1.60"/>
    </edge>
    <edge id="upstream" from="start" to="zone_in" priority="-1">
        <lane id="upstream_0" index="0" speed="33.33" length="1500.00" shape="0.00,-1.60 1500.00,-1.60"/>
    </edge>
    <edge id="zone" from="zone_in" to="zone_out" priority="-1">
        <lane id="zone_0" index="0" speed="8.33" length="500.00" shape="1500.00,-1.60 2000.00,-1.60"/>
    </edge>

    <junction id="end" type="dead_end" x="4000.00" y="0.00" incLanes="downstream_0" intLanes="" shape="4000.00,-3.20 4000.00,0.00"/>
    <junction id="start" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-3.20"/>
    <junction id="zone_in" type="priority" x="1500.00" y="0.00" incLanes="upstream_0" intLanes=":zone_in_0_0" shape="1500.00,0.00 1500.00,-3.20 1500.00,0.00">
        <request index="0" response="0" foes="0" cont="0"/>
    </junction>
    <junction id="zone_out" type="priority" x="2000.00" y="0.00" incLanes="zone_0" intLanes=":zone_out_0_0" shape="2000.00,0.00 2000.00,-3.20 2000.00,0.00">
        <request index="0" response="0" foes="0" cont="0"/>
    </junction>

    <connection from="upstream" to="zone" fromLane="0" toLane="0" via=":zone_in_0_0" dir="s" state="M"/>
    <connection from="zone" to="downstream" fromLane="0" toLane="0" via=":zone_out_0_0" dir="s" state="M"/>

    <connection from=":zone_in_0" to="zone" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":zone_out_0" to="downstream" fromLane="0" toLane="0" dir="s" state="M"/>

</net>
