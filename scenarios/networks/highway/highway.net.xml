<?xml version="1.0" encoding="UTF-8"?>

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,2500.00,0.00" origBoundary="0.00,0.00,2500.00,0.00" projParameter="!"/>

    <edge id="hw" from="h0" to="h1" priority="-1">
        <lane id="hw_0" index="0" speed="33.33" length="2500.00" width="3.50" shape="0.00,-12.25 2500.00,-12.25"/>
        <lane id="hw_1" index="1" speed="33.33" length="2500.00" width="3.50" shape="0.00,-8.75 2500.00,-8.75"/>
        <lane id="hw_2" index="2" speed="33.33" length="2500.00" width="3.50" shape="0.00,-5.25 2500.00,-5.25"/>
        <lane id="hw_3" index="3" speed="33.33" length="2500.00" width="3.50" shape="0.00,-1.75 2500.00,-1.75"/>
    </edge>

    <junction id="h0" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-14.00"/>
    <junction id="h1" type="dead_end" x="2500.00" y="0.00" incLanes="hw_0 hw_1 hw_2 hw_3" intLanes="" shape="2500.00,-14.00 2500.00,0.00"/>

</net>
