<?xml version="1.0"?>
<!-- mqs dialect: what common.xml lacks for a cooperative-localization swarm in SITL.
     Message ids 60101-60107 (private range above 60100). Every vector is MAVLink LOCAL_NED
     (x north, y east, z down) unless stated; every time is simulation time since the run's
     start (step 0), in microseconds. Field-by-field documentation: docs/wire.md. -->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <dialect>0</dialect>
  <enums>
    <enum name="MQS_ORDER_FLAGS" bitmask="true">
      <description>Which derivative orders of a state message hold valid values (order 0 = position ... 3 = jerk, 4 = snap). Fields of orders whose bit is clear are zero and must be ignored.</description>
      <entry value="1" name="MQS_ORDER_POSITION">
        <description>Order 0: position valid.</description>
      </entry>
      <entry value="2" name="MQS_ORDER_VELOCITY">
        <description>Order 1: velocity valid.</description>
      </entry>
      <entry value="4" name="MQS_ORDER_ACCELERATION">
        <description>Order 2: acceleration valid.</description>
      </entry>
      <entry value="8" name="MQS_ORDER_JERK">
        <description>Order 3: jerk valid.</description>
      </entry>
      <entry value="16" name="MQS_ORDER_SNAP">
        <description>Order 4: snap valid.</description>
      </entry>
    </enum>
    <enum name="MQS_CUSTOM_MODE">
      <description>HEARTBEAT.custom_mode of an mqs vehicle (with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set in base_mode); also param2 of MAV_CMD_DO_SET_MODE. The values are ArduCopter's numbers for the nearest modes (LOITER 5, GUIDED 4, LAND 9): ground stations name a QUADROTOR's custom modes by ArduCopter's table whatever its autopilot, so MAVProxy shows and sets these by name.</description>
      <entry value="5" name="MQS_CUSTOM_MODE_HOLD">
        <description>Hold the current position; setpoints are ignored.</description>
      </entry>
      <entry value="4" name="MQS_CUSTOM_MODE_GUIDED">
        <description>Track SET_POSITION_TARGET_LOCAL_NED setpoints (from the fusion center or any ground station).</description>
      </entry>
      <entry value="9" name="MQS_CUSTOM_MODE_LAND">
        <description>Descend onto the ground below the current position (MAV_CMD_NAV_LAND enters it); setpoints are ignored. At touchdown the vehicle disarms and returns to HOLD.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="60101" name="MQS_RELATIVE_STATE">
      <description>Follower to fusion center: one relative measurement r_j - r_i (and its derivatives) of the sender (follower i) to one in-neighbour j, in LOCAL_NED axes. One message per in-neighbour per step.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the measurement since step 0.</field>
      <field type="uint8_t" name="neighbour_sysid">System id (agent id) of the in-neighbour j that was measured.</field>
      <field type="uint8_t" name="valid_orders" enum="MQS_ORDER_FLAGS" display="bitmask">Derivative orders present in this message (bits 0..3).</field>
      <field type="float[3]" name="pos_ned" units="m">Relative position r_j - r_i, NED.</field>
      <field type="float[3]" name="vel_ned" units="m/s">Relative velocity, NED.</field>
      <field type="float[3]" name="acc_ned" units="m/s/s">Relative acceleration, NED.</field>
      <field type="float[3]" name="jerk_ned" units="m/s/s/s">Relative jerk, NED.</field>
    </message>
    <message id="60102" name="MQS_LEADER_HIGHER_ORDER">
      <description>Leader to fusion center: the orders of an absolute measurement that LOCAL_POSITION_NED lacks, sent in the same datagram as the LOCAL_POSITION_NED that carries position and velocity (whose time_boot_ms equals time_usec / 1000, rounded down).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the measurement since step 0.</field>
      <field type="uint8_t" name="valid_orders" enum="MQS_ORDER_FLAGS" display="bitmask">Measured orders of the whole measurement (bits 0..3), including position and velocity carried by LOCAL_POSITION_NED.</field>
      <field type="float[3]" name="acc_ned" units="m/s/s">Measured acceleration, NED.</field>
      <field type="float[3]" name="jerk_ned" units="m/s/s/s">Measured jerk, NED.</field>
    </message>
    <message id="60103" name="MQS_SETPOINT_HIGHER_ORDER">
      <description>Ground station to vehicle: jerk and snap feed-forward of the setpoint sent in the same datagram as SET_POSITION_TARGET_LOCAL_NED (same time_boot_ms = time_usec / 1000, rounded down, and same coordinate_frame). A vehicle that receives no such message uses zero jerk and snap.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time the setpoint applies to.</field>
      <field type="uint8_t" name="target_system">Target vehicle system id (agent id).</field>
      <field type="uint8_t" name="target_component">Target component id.</field>
      <field type="uint8_t" name="valid_orders" enum="MQS_ORDER_FLAGS" display="bitmask">Bits 3 (jerk) and 4 (snap): which of the two fields are valid.</field>
      <field type="float[3]" name="jerk_ned" units="m/s/s/s">Jerk set-point, axes of the companion coordinate_frame.</field>
      <field type="float[3]" name="snap_ned" units="m/s/s/s/s">Snap set-point, axes of the companion coordinate_frame.</field>
    </message>
    <message id="60104" name="MQS_TRUTH">
      <description>Vehicle to vehicle only (truth channel, never read by the fusion center): the sender's true position ... jerk, for its out-neighbours' relative sensing.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the true state.</field>
      <field type="float[3]" name="pos_ned" units="m">True position, NED.</field>
      <field type="float[3]" name="vel_ned" units="m/s">True velocity, NED.</field>
      <field type="float[3]" name="acc_ned" units="m/s/s">True acceleration, NED.</field>
      <field type="float[3]" name="jerk_ned" units="m/s/s/s">True jerk, NED.</field>
    </message>
    <message id="60105" name="MQS_TICK">
      <description>Fusion center to every vehicle (lockstep clock): start step `step` at simulation time time_usec; the vehicle senses, sends its measurement, and integrates over dt_usec once its setpoint for this step arrived.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step, step * dt_usec.</field>
      <field type="uint32_t" name="step">Step index k, from 0.</field>
      <field type="uint32_t" name="dt_usec" units="us">Step length.</field>
      <field type="uint8_t" name="target_system">Target vehicle system id; 0 = every vehicle.</field>
    </message>
    <message id="60106" name="MQS_TICK_ACK">
      <description>Vehicle to fusion center (lockstep clock): the vehicle finished step `step` (integrated to time_usec + dt) and is ready for step + 1.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the finished step (the tick's time_usec).</field>
      <field type="uint32_t" name="step">Index of the finished step.</field>
    </message>
    <message id="60107" name="MQS_NEIGHBOURS">
      <description>Fusion center to one vehicle: its neighbours in the measurement graph after the graph was re-selected (a vehicle lost or taken back). relation 0: the in-neighbours the target measures, in the order its MQS_RELATIVE_STATE messages use from the step after time_usec on; relation 1: the vehicles that measure the target (where its truth goes when it is sent as MQS_TRUTH datagrams), the first 32; relation 2: 32 more of them, after a relation 1. Sent to each vehicle the fusion center reaches whose set changed, with the answer of the step whose time_usec it carries (a vehicle it cannot reach then is told once it reaches it).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step this set was chosen at; it applies from the next step.</field>
      <field type="uint8_t" name="target_system">Target vehicle system id (agent id).</field>
      <field type="uint8_t" name="target_component">Target component id.</field>
      <field type="uint8_t" name="relation">0: in-neighbours (whom the target measures); 1: out-neighbours (who measures the target); 2: more out-neighbours, appended to the last relation 1.</field>
      <field type="uint8_t" name="count">How many of sysids are valid (the rest are 0).</field>
      <field type="uint8_t[32]" name="sysids">Agent ids, count of them.</field>
    </message>
  </messages>
</mavlink>
