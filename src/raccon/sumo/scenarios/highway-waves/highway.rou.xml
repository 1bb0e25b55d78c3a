<?xml version="1.0" encoding="UTF-8"?>
<!-- Traffic of the highway-waves scenario: a single-lane highway whose 500 m work zone
     (30 km/h) is a bottleneck. Demand (2,250 vehicles/h) exceeds what the zone lets through,
     so a queue grows upstream of it; the IDM cars, with a sluggish 1.0 m/s^2 acceleration,
     are string unstable, so the queue moves in stop-and-go waves. The vehicle "leader"
     departs at 180 s into the waves: raccon's string follows it.
     Every type drives without SUMO's dawdling (sigma 0): SUMO draws a
     vehicle's dawdling from its lane's random number generator, which the vehicles behind
     raccon's string share, so with it an attacked run's leader would drift from its benign
     run's. The seed still varies the traffic through the speed factors drawn at loading. -->
<routes>
    <vType id="car" vClass="passenger" length="4.8" minGap="2.5" carFollowModel="IDM"
           accel="1.0" decel="2.0" sigma="0" tau="1.0" speedDev="0.1"/>
    <vType id="truck" vClass="truck" length="12.0" minGap="3.0" accel="1.0" decel="4.0"
           sigma="0" tau="1.2" speedFactor="0.9" speedDev="0.05"/>
    <route id="highway" edges="upstream zone downstream"/>
    <flow id="cars" type="car" route="highway" begin="0" end="3600" vehsPerHour="2100"
          departSpeed="max" departLane="first"/>
    <flow id="trucks" type="truck" route="highway" begin="0" end="3600" vehsPerHour="150"
          departSpeed="max" departLane="first"/>
    <vehicle id="leader" type="car" route="highway" depart="180" departSpeed="max"/>
</routes>
