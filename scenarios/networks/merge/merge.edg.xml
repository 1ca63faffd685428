<edges>
    <edge id="m_in" from="m0" to="mj" numLanes="3" speed="33.33" priority="3"/>
    <edge id="m_acc" from="mj" to="ma" numLanes="4" speed="33.33" priority="3"/>
    <edge id="m_out" from="ma" to="m1" numLanes="3" speed="33.33" priority="3"/>
    <edge id="ramp" from="r0" to="mj" numLanes="1" speed="22.22" priority="1" shape="250.00,-160.00 520.00,-40.00 640.00,-14.50 700.00,-10.50"/>
</edges>
