<nodes>
    <node id="c" x="0.00" y="0.00" type="priority"/>
    <node id="n" x="0.00" y="250.00" type="priority"/>
    <node id="s" x="0.00" y="-250.00" type="priority"/>
    <node id="e" x="250.00" y="0.00" type="priority"/>
    <node id="w" x="-250.00" y="0.00" type="priority"/>
</nodes>
