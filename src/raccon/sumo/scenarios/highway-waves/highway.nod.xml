<nodes>
    <node id="start" x="0" y="0"/>
    <node id="zone_in" x="1500" y="0"/>
    <node id="zone_out" x="2000" y="0"/>
    <node id="end" x="4000" y="0"/>
</nodes>
