<nodes>
    <node id="o0" x="0.00" y="0.00" type="priority"/>
    <node id="o1" x="1500.00" y="0.00" type="priority"/>
</nodes>
