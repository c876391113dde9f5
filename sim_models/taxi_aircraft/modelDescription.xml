<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="TaxiAircraft"
  guid="{8c4f0a52-3b1d-4e7a-9a6e-5f2c1d7b9e31}"
  description="Taxiing Night Vapor class tail-dragger (~25 g): PPM throttle/rudder in, ENU pose out. Kinematic bicycle, first-order motor and rudder lags, rolling/static friction, linear+quadratic drag, simple crosswind drift and weathercock."
  author="SAFE-TAXI"
  version="1.0.0"
  license="Apache-2.0"
  generationTool="SAFE-TAXI sim_models/build.py"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="TaxiAircraft"
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="taxi_aircraft.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="1"/>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="us"><BaseUnit s="1" factor="1e-6"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
    <Unit name="N.s2/m2"><BaseUnit kg="1" m="-1"/></Unit>
    <Unit name="rad">
      <BaseUnit rad="1"/>
      <DisplayUnit name="deg" factor="57.29577951308232"/>
    </Unit>
    <Unit name="rad/m"><BaseUnit rad="1" m="-1"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logStatusError" description="Errors"/>
    <Category name="logAll" description="Debug messages"/>
  </LogCategories>

  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="0.01"/>

  <ModelVariables>
    <!-- index 1..4: inputs -->
    <ScalarVariable name="ppm_throttle_us" valueReference="0" causality="input" variability="continuous"
      description="Throttle PPM pulse width; 1000..2000 us maps to throttle 0..1 (clamped)">
      <Real unit="us" start="1000.0" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="ppm_rudder_us" valueReference="1" causality="input" variability="continuous"
      description="Rudder PPM pulse width; 1000..2000 us maps to -rudder_max..+rudder_max; above 1500 us = yaw left = CCW (clamped)">
      <Real unit="us" start="1500.0" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="wind_x" valueReference="2" causality="input" variability="continuous"
      description="Wind (air velocity over ground), East component">
      <Real unit="m/s" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="wind_y" valueReference="3" causality="input" variability="continuous"
      description="Wind (air velocity over ground), North component">
      <Real unit="m/s" start="0.0"/>
    </ScalarVariable>

    <!-- index 5..10: outputs -->
    <ScalarVariable name="px" valueReference="10" causality="output" variability="continuous" initial="calculated"
      description="East position of the main-gear axle mid-point (ENU)">
      <Real unit="m"/>
    </ScalarVariable>
    <ScalarVariable name="py" valueReference="11" causality="output" variability="continuous" initial="calculated"
      description="North position of the main-gear axle mid-point (ENU)">
      <Real unit="m"/>
    </ScalarVariable>
    <ScalarVariable name="theta" valueReference="12" causality="output" variability="continuous" initial="calculated"
      description="Heading from +x (East), CCW positive, wrapped to (-pi, pi]">
      <Real unit="rad" displayUnit="deg"/>
    </ScalarVariable>
    <ScalarVariable name="v" valueReference="13" causality="output" variability="continuous" initial="calculated"
      description="Forward ground speed along heading (>= 0)">
      <Real unit="m/s" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="throttle_filtered" valueReference="14" causality="output" variability="continuous" initial="calculated"
      description="Throttle after the first-order motor lag (0..1)">
      <Real unit="1"/>
    </ScalarVariable>
    <ScalarVariable name="rudder_angle" valueReference="15" causality="output" variability="continuous" initial="calculated"
      description="Effective steering (rudder/tail-wheel) angle after the first-order lag, CCW positive">
      <Real unit="rad" displayUnit="deg"/>
    </ScalarVariable>

    <!-- index 11..30: parameters -->
    <ScalarVariable name="mass" valueReference="100" causality="parameter" variability="fixed" initial="exact"
      description="Aircraft mass">
      <Real unit="kg" start="0.025" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="g" valueReference="101" causality="parameter" variability="fixed" initial="exact"
      description="Gravitational acceleration">
      <Real unit="m/s2" start="9.81" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="wheelbase" valueReference="102" causality="parameter" variability="fixed" initial="exact"
      description="Main gear to tail wheel distance L of the bicycle model">
      <Real unit="m" start="0.5" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="tau_motor" valueReference="103" causality="parameter" variability="tunable" initial="exact"
      description="Motor (throttle) first-order lag time constant; 0 = no lag">
      <Real unit="s" start="0.031" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="tau_rudder" valueReference="104" causality="parameter" variability="tunable" initial="exact"
      description="Rudder/steering first-order lag time constant; 0 = no lag">
      <Real unit="s" start="0.056" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="k_thrust" valueReference="105" causality="parameter" variability="tunable" initial="exact"
      description="Thrust at full (filtered) throttle: thrust = k_thrust * throttle_filtered">
      <Real unit="N" start="0.14" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="mu_roll" valueReference="106" causality="parameter" variability="tunable" initial="exact"
      description="Rolling friction coefficient (force mu_roll*m*g opposing motion while rolling)">
      <Real unit="1" start="0.03" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="mu_static" valueReference="107" causality="parameter" variability="tunable" initial="exact"
      description="Static (breakaway) friction coefficient: at rest, the aircraft moves only when thrust exceeds mu_static*m*g">
      <Real unit="1" start="0.05" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="c_drag" valueReference="108" causality="parameter" variability="tunable" initial="exact"
      description="Linear speed-dependent drag coefficient (force c_drag*v)">
      <Real unit="N.s/m" start="0.04" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="c_drag_quad" valueReference="109" causality="parameter" variability="tunable" initial="exact"
      description="Quadratic aerodynamic drag coefficient (force c_drag_quad*v^2)">
      <Real unit="N.s2/m2" start="0.0" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="rudder_max" valueReference="110" causality="parameter" variability="fixed" initial="exact"
      description="Steering angle at full rudder (pulse width 1000 or 2000 us)">
      <Real unit="rad" displayUnit="deg" start="0.5235987755982988" min="0.0" max="1.5707963267948966"/>
    </ScalarVariable>
    <ScalarVariable name="k_drift" valueReference="111" causality="parameter" variability="tunable" initial="exact"
      description="Lateral drift speed per unit crosswind component normal to heading (while rolling)">
      <Real unit="1" start="0.05"/>
    </ScalarVariable>
    <ScalarVariable name="k_weathercock" valueReference="112" causality="parameter" variability="tunable" initial="exact"
      description="Weathercock yaw rate per unit crosswind component normal to heading (nose into wind, while rolling)">
      <Real unit="rad/m" start="0.1"/>
    </ScalarVariable>
    <ScalarVariable name="px0" valueReference="113" causality="parameter" variability="fixed" initial="exact"
      description="Initial px">
      <Real unit="m" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="py0" valueReference="114" causality="parameter" variability="fixed" initial="exact"
      description="Initial py">
      <Real unit="m" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="theta0" valueReference="115" causality="parameter" variability="fixed" initial="exact"
      description="Initial heading (from +x, CCW)">
      <Real unit="rad" displayUnit="deg" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="v0" valueReference="116" causality="parameter" variability="fixed" initial="exact"
      description="Initial forward speed (negative values are taken as 0)">
      <Real unit="m/s" start="0.0" min="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="throttle_filtered0" valueReference="117" causality="parameter" variability="fixed" initial="exact"
      description="Initial state of the motor lag">
      <Real unit="1" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="rudder_angle0" valueReference="118" causality="parameter" variability="fixed" initial="exact"
      description="Initial state of the rudder lag">
      <Real unit="rad" displayUnit="deg" start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="h_internal" valueReference="119" causality="parameter" variability="fixed" initial="exact"
      description="Maximum internal integration sub-step (each communication step is split into equal sub-steps no longer than this)">
      <Real unit="s" start="0.001" min="0.0" max="0.1"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="5" dependencies=""/>
      <Unknown index="6" dependencies=""/>
      <Unknown index="7" dependencies=""/>
      <Unknown index="8" dependencies=""/>
      <Unknown index="9" dependencies=""/>
      <Unknown index="10" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="5"/>
      <Unknown index="6"/>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="10"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
