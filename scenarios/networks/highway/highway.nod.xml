<nodes>
    <node id="h0" x="0.00" y="0.00" type="priority"/>
    <node id="h1" x="2500.00" y="0.00" type="priority"/>
</nodes>
