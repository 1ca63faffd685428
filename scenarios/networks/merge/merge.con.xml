<connections>
    <connection from="ramp" to="m_acc" fromLane="0" toLane="0"/>
    <connection from="m_in" to="m_acc" fromLane="0" toLane="1"/>
    <connection from="m_in" to="m_acc" fromLane="1" toLane="2"/>
    <connection from="m_in" to="m_acc" fromLane="2" toLane="3"/>
    <connection from="m_acc" to="m_out" fromLane="0" toLane="0"/>
    <connection from="m_acc" to="m_out" fromLane="1" toLane="0"/>
    <connection from="m_acc" to="m_out" fromLane="2" toLane="1"/>
    <connection from="m_acc" to="m_out" fromLane="3" toLane="2"/>
</connections>
