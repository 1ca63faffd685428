<routes>
    <vType id="car" vClass="passenger" length="4.60" width="1.90" height="1.60" minGap="2.50" accel="2.60" decel="4.50" emergencyDecel="9.00" sigma="0.50" maxSpeed="50.00" speedFactor="normc(1.00,0.10,0.20,2.00)"/>
    <vType id="truck" vClass="truck" length="12.00" width="2.55" height="3.80" minGap="3.00" accel="1.30" decel="4.00" emergencyDecel="7.00" sigma="0.50" maxSpeed="25.00" speedFactor="normc(1.00,0.05,0.20,2.00)"/>
    <vType id="bus" vClass="bus" length="12.00" width="2.55" height="3.20" minGap="3.00" accel="1.20" decel="4.00" emergencyDecel="7.00" sigma="0.50" maxSpeed="27.00" speedFactor="normc(1.00,0.05,0.20,2.00)"/>
    <route id="main" edges="hw"/>
</routes>
