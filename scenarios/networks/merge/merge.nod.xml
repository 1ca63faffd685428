<nodes>
    <node id="m0" x="0.00" y="0.00" type="priority"/>
    <node id="mj" x="700.00" y="0.00" type="priority"/>
    <node id="ma" x="950.00" y="0.00" type="priority"/>
    <node id="m1" x="1800.00" y="0.00" type="priority"/>
    <node id="r0" x="250.00" y="-160.00" type="priority"/>
</nodes>
