<edges>
    <edge id="upstream" from="start" to="zone_in" numLanes="1" speed="33.33"/>
    <edge id="zone" from="zone_in" to="zone_out" numLanes="1" speed="8.33"/>
    <edge id="downstream" from="zone_out" to="end" numLanes="1" speed="33.33"/>
</edges>
