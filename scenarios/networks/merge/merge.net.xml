<?xml version="1.0" encoding="UTF-8"?>

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,-160.00,1800.00,0.00" origBoundary="0.00,-160.00,1800.00,0.00" projParameter="!"/>

    <edge id=":ma_0" function="internal">
        <lane id=":ma_0_0" index="0" speed="33.33" length="8.24" width="3.50" shape="946.00,-12.25 948.48,-11.70 950.00,-10.50 951.52,-9.30 954.00,-8.75"/>
        <lane id=":ma_0_1" index="1" speed="33.33" length="8.24" width="3.50" shape="946.00,-8.75 954.00,-8.75"/>
        <lane id=":ma_0_2" index="2" speed="33.33" length="8.24" width="3.50" shape="946.00,-5.25 954.00,-5.25"/>
        <lane id=":ma_0_3" index="3" speed="33.33" length="8.24" width="3.50" shape="946.00,-1.75 954.00,-1.75"/>
    </edge>
    <edge id=":mj_0" function="internal">
        <lane id=":mj_0_0" index="0" speed="27.77" length="3.00" width="3.50" shape="698.45,-12.36 701.44,-12.25"/>
    </edge>
    <edge id=":mj_1" function="internal">
        <lane id=":mj_1_0" index="0" speed="33.33" length="3.00" width="3.50" shape="698.45,-8.75 701.44,-8.75"/>
        <lane id=":mj_1_1" index="1" speed="33.33" length="3.00" width="3.50" shape="698.45,-5.25 701.44,-5.25"/>
        <lane id=":mj_1_2" index="2" speed="33.33" length="3.00" width="3.50" shape="698.45,-1.75 701.44,-1.75"/>
    </edge>

    <edge id="m_acc" from="mj" to="ma" priority="3">
        <lane id="m_acc_0" index="0" speed="33.33" length="244.56" width="3.50" acceleration="1" shape="701.44,-12.25 946.00,-12.25"/>
        <lane id="m_acc_1" index="1" speed="33.33" length="244.56" width="3.50" shape="701.44,-8.75 946.00,-8.75"/>
        <lane id="m_acc_2" index="2" speed="33.33" length="244.56" width="3.50" shape="701.44,-5.25 946.00,-5.25"/>
        <lane id="m_acc_3" index="3" speed="33.33" length="244.56" width="3.50" shape="701.44,-1.75 946.00,-1.75"/>
    </edge>
    <edge id="m_in" from="m0" to="mj" priority="3">
        <lane id="m_in_0" index="0" speed="33.33" length="698.45" width="3.50" shape="0.00,-8.75 698.45,-8.75"/>
        <lane id="m_in_1" index="1" speed="33.33" length="698.45" width="3.50" shape="0.00,-5.25 698.45,-5.25"/>
        <lane id="m_in_2" index="2" speed="33.33" length="698.45" width="3.50" shape="0.00,-1.75 698.45,-1.75"/>
    </edge>
    <edge id="m_out" from="ma" to="m1" priority="3">
        <lane id="m_out_0" index="0" speed="33.33" length="846.00" width="3.50" shape="954.00,-8.75 1800.00,-8.75"/>
        <lane id="m_out_1" index="1" speed="33.33" length="846.00" width="3.50" shape="954.00,-5.25 1800.00,-5.25"/>
        <lane id="m_out_2" index="2" speed="33.33" length="846.00" width="3.50" shape="954.00,-1.75 1800.00,-1.75"/>
    </edge>
    <edge id="ramp" from="r0" to="mj" priority="1" shape="250.00,-160.00 520.00,-40.00 640.00,-14.50 700.00,-10.50">
        <lane id="ramp_0" index="0" speed="22.22" length="475.99" width="3.50" shape="250.71,-161.60 520.54,-41.67 640.24,-16.24 698.45,-12.36"/>
    </edge>

    <junction id="m0" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-10.50"/>
    <junction id="m1" type="dead_end" x="1800.00" y="0.00" incLanes="m_out_0 m_out_1 m_out_2" intLanes="" shape="1800.00,-10.50 1800.00,0.00"/>
    <junction id="ma" type="priority" x="950.00" y="0.00" incLanes="m_acc_0 m_acc_1 m_acc_2 m_acc_3" intLanes=":ma_0_0 :ma_0_1 :ma_0_2 :ma_0_3" shape="954.00,0.00 954.00,-10.50 950.96,-11.41 949.04,-13.09 947.81,-13.74 946.00,-14.00 946.00,0.00">
        <request index="0" response="0010" foes="0010" cont="0"/>
        <request index="1" response="0000" foes="0001" cont="0"/>
        <request index="2" response="0000" foes="0000" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="mj" type="priority" x="700.00" y="0.00" incLanes="ramp_0 m_in_0 m_in_1 m_in_2" intLanes=":mj_0_0 :mj_1_0 :mj_1_1 :mj_1_2" shape="701.44,0.00 701.44,-14.00 698.45,-14.11 698.44,0.00">
        <request index="0" response="0000" foes="0000" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0000" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="r0" type="dead_end" x="250.00" y="-160.00" incLanes="" intLanes="" shape="250.00,-160.00 251.42,-163.20"/>

    <connection from="m_acc" to="m_out" fromLane="0" toLane="0" via=":ma_0_0" dir="s" state="m"/>
    <connection from="m_acc" to="m_out" fromLane="1" toLane="0" keepClear="0" via=":ma_0_1" dir="s" state="M"/>
    <connection from="m_acc" to="m_out" fromLane="2" toLane="1" keepClear="0" via=":ma_0_2" dir="s" state="M"/>
    <connection from="m_acc" to="m_out" fromLane="3" toLane="2" keepClear="0" via=":ma_0_3" dir="s" state="M"/>
    <connection from="m_in" to="m_acc" fromLane="0" toLane="1" via=":mj_1_0" dir="s" state="M"/>
    <connection from="m_in" to="m_acc" fromLane="1" toLane="2" via=":mj_1_1" dir="s" state="M"/>
    <connection from="m_in" to="m_acc" fromLane="2" toLane="3" via=":mj_1_2" dir="s" state="M"/>
    <connection from="ramp" to="m_acc" fromLane="0" toLane="0" via=":mj_0_0" dir="s" state="M"/>

    <connection from=":ma_0" to="m_out" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":ma_0" to="m_out" fromLane="1" toLane="0" dir="s" state="M"/>
    <connection from=":ma_0" to="m_out" fromLane="2" toLane="1" dir="s" state="M"/>
    <connection from=":ma_0" to="m_out" fromLane="3" toLane="2" dir="s" state="M"/>
    <connection from=":mj_0" to="m_acc" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":mj_1" to="m_acc" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":mj_1" to="m_acc" fromLane="1" toLane="2" dir="s" state="M"/>
    <connection from=":mj_1" to="m_acc" fromLane="2" toLane="3" dir="s" state="M"/>

</net>
