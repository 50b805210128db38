<?xml version="1.0"?>
<!--
  The MAVLink subset spoken on the serial link between the companion (Raspberry Pi) and the
  base (Arduino Mega motor controller). This file is the single source: the firmware's C headers
  and the companion's Python module are generated from it (see dialect/generate.py).

  Addresses on this link: both ends use the vehicle's system id (1). The companion is component
  191 (MAV_COMP_ID_ONBOARD_COMPUTER), the base is component 158 (MAV_COMP_ID_PERIPHERAL).

  Message ids 51200..51209 are reserved for this dialect; they collide with nothing in
  common.xml, ardupilotmega.xml or any dialect pymavlink ships (tests/test_dialect.py checks).
  The ids need MAVLink 2 framing (the link runs MAVLink 2 only).
-->
<mavlink>
  <include>minimal.xml</include>
  <version>1</version>
  <dialect>0</dialect>
  <enums>
    <enum name="BASE_STATUS_FLAGS" bitmask="true">
      <description>State bits of the base, reported in BASE_STATUS.flags.</description>
      <entry value="1" name="BASE_STATUS_FLAGS_ARMED">
        <description>The last valid motor command was armed and outputs follow commands.</description>
      </entry>
      <entry value="2" name="BASE_STATUS_FLAGS_KILLED">
        <description>The kill latch is set: outputs are neutral and the motor enable is off until BASE_CLEAR_KILL.</description>
      </entry>
      <entry value="4" name="BASE_STATUS_FLAGS_WATCHDOG_TRIPPED">
        <description>No valid motor command for the watchdog timeout (500 ms), or none since boot: outputs are neutral.</description>
      </entry>
      <entry value="8" name="BASE_STATUS_FLAGS_ESTOP_INPUT_ACTIVE">
        <description>The hardware e-stop input is asserted right now (pin low).</description>
      </entry>
      <entry value="16" name="BASE_STATUS_FLAGS_OUTPUTS_REPORTED">
        <description>BASE_STATUS.servo_pwm_us and relay_mask carry the auxiliary outputs the base applied. A base older than these extension fields never sets this bit, and its frames decode with them zero: they then say nothing.</description>
      </entry>
    </enum>
    <enum name="BASE_KILL_SOURCE">
      <description>What set the kill latch.</description>
      <entry value="0" name="BASE_KILL_SOURCE_NONE">
        <description>Not killed.</description>
      </entry>
      <entry value="1" name="BASE_KILL_SOURCE_COMMAND">
        <description>A BASE_KILL message from the companion.</description>
      </entry>
      <entry value="2" name="BASE_KILL_SOURCE_ESTOP_INPUT">
        <description>The hardware e-stop input (wireless e-stop relay or RC receiver channel).</description>
      </entry>
    </enum>
    <enum name="BASE_LED_PATTERN">
      <description>Status light patterns (University Rover Challenge signal).</description>
      <entry value="0" name="BASE_LED_PATTERN_OFF">
        <description>All lights off.</description>
      </entry>
      <entry value="1" name="BASE_LED_PATTERN_AUTONOMOUS">
        <description>Solid red: operating autonomously.</description>
      </entry>
      <entry value="2" name="BASE_LED_PATTERN_TELEOPERATED">
        <description>Solid blue: teleoperated (manual).</description>
      </entry>
      <entry value="3" name="BASE_LED_PATTERN_ARRIVED">
        <description>Flashing green (1 Hz): arrived at the goal.</description>
      </entry>
    </enum>
    <enum name="BASE_RESET_CAUSE" bitmask="true">
      <description>Why the base last reset (the AVR MCUSR bits).</description>
      <entry value="1" name="BASE_RESET_CAUSE_POWER_ON">
        <description>Power-on reset.</description>
      </entry>
      <entry value="2" name="BASE_RESET_CAUSE_EXTERNAL">
        <description>External reset pin (for example the USB serial DTR line).</description>
      </entry>
      <entry value="4" name="BASE_RESET_CAUSE_BROWN_OUT">
        <description>Brown-out reset.</description>
      </entry>
      <entry value="8" name="BASE_RESET_CAUSE_WATCHDOG">
        <description>The AVR hardware watchdog reset a hung main loop.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="51200" name="BASE_MOTOR_COMMAND">
      <description>Companion to base: motor outputs. Must arrive at least every 500 ms or the base goes neutral by itself (watchdog). Outputs move toward the commanded values under the base's ramp limit; disarming goes neutral at once. A command whose seq is not newer than the last accepted one is ignored, except after a watchdog trip or a clear-kill, when any seq is accepted.</description>
      <field type="uint8_t" name="target_system">System ID of the base.</field>
      <field type="uint8_t" name="target_component">Component ID of the base (or 0 for any).</field>
      <field type="int16_t" name="left_permille">Left motor output, per mille of full PWM, -1000..1000; negative is reverse.</field>
      <field type="int16_t" name="right_permille">Right motor output, per mille of full PWM, -1000..1000; negative is reverse.</field>
      <field type="uint16_t" name="seq">Command sequence number, incremented (with wrap-around) for every new command.</field>
      <field type="uint8_t" name="armed">1: outputs follow the command; 0: neutral.</field>
    </message>
    <message id="51201" name="BASE_STATUS">
      <description>Base to companion, at 10 Hz: state, applied outputs and measurements. The extension fields (servo_pwm_us, relay_mask) echo the auxiliary outputs the base applied; a base without them sends the frame without them and leaves BASE_STATUS_FLAGS_OUTPUTS_REPORTED clear.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Time since the base booted.</field>
      <field type="uint32_t" name="firmware_version">Firmware version: major &lt;&lt; 24 | minor &lt;&lt; 16 | patch &lt;&lt; 8 | type (0 dev, 255 official).</field>
      <field type="uint16_t" name="flags" enum="BASE_STATUS_FLAGS" display="bitmask">State bits.</field>
      <field type="uint8_t" name="kill_source" enum="BASE_KILL_SOURCE">What set the kill latch, or NONE.</field>
      <field type="int16_t" name="left_permille">Left output applied now, per mille of full PWM; negative is reverse.</field>
      <field type="int16_t" name="right_permille">Right output applied now, per mille of full PWM; negative is reverse.</field>
      <field type="uint16_t" name="battery_mv" units="mV">Battery voltage.</field>
      <field type="int16_t" name="left_current_ca" units="cA">Left motor current.</field>
      <field type="int16_t" name="right_current_ca" units="cA">Right motor current.</field>
      <field type="uint16_t" name="watchdog_trips">Number of times the command watchdog went neutral since boot.</field>
      <field type="uint16_t" name="last_seq">seq of the last accepted motor command.</field>
      <field type="uint16_t" name="last_cmd_age_ms" units="ms">Time since the last accepted motor command (65535: none or longer).</field>
      <field type="uint16_t" name="rx_errors">Frames dropped by the parser since boot (bad CRC, unknown message, overflow).</field>
      <field type="uint16_t" name="rejected_cmds">Well-formed frames refused since boot (wrong system or component, out of range, stale seq).</field>
      <field type="uint8_t" name="led_pattern" enum="BASE_LED_PATTERN">Status light pattern shown.</field>
      <field type="uint8_t" name="reset_cause" enum="BASE_RESET_CAUSE" display="bitmask">Why the base last reset.</field>
      <extensions/>
      <field type="uint16_t[3]" name="servo_pwm_us" units="us">Pulse width each servo output applies now (0: no pulses), after every refusal and every turn-off of its own (kill, watchdog); valid when flags has OUTPUTS_REPORTED.</field>
      <field type="uint8_t" name="relay_mask" display="bitmask">Relay outputs on now (bit i: relay i), as the pins are; valid when flags has OUTPUTS_REPORTED.</field>
    </message>
    <message id="51202" name="BASE_KILL">
      <description>Companion to base: set the kill latch. Outputs go neutral and the motor enable goes off at once, and stay so whatever motor commands arrive, until BASE_CLEAR_KILL. Send repeatedly until BASE_STATUS shows KILLED.</description>
      <field type="uint8_t" name="target_system">System ID of the base.</field>
      <field type="uint8_t" name="target_component">Component ID of the base (or 0 for any).</field>
    </message>
    <message id="51203" name="BASE_CLEAR_KILL">
      <description>Companion to base: clear the kill latch. Refused while the hardware e-stop input is asserted. Outputs stay neutral until the next valid motor command, which may have any seq.</description>
      <field type="uint8_t" name="target_system">System ID of the base.</field>
      <field type="uint8_t" name="target_component">Component ID of the base (or 0 for any).</field>
    </message>
    <message id="51204" name="BASE_LED">
      <description>Companion to base: status light pattern.</description>
      <field type="uint8_t" name="target_system">System ID of the base.</field>
      <field type="uint8_t" name="target_component">Component ID of the base (or 0 for any).</field>
      <field type="uint8_t" name="pattern" enum="BASE_LED_PATTERN">Pattern to show.</field>
    </message>
    <message id="51205" name="BASE_OUTPUTS">
      <description>Companion to base: the auxiliary servo and relay outputs, the whole state in one frame (sent on change and once a second). Refused as a whole (counted in rejected_cmds) if a pulse width is neither 0 nor 500..2500 us, or if anything would be on while the kill latch is set or the command watchdog has tripped; all off is always accepted. The base turns every output off by itself on a kill and on a watchdog trip, and they stay off until the next BASE_OUTPUTS.</description>
      <field type="uint8_t" name="target_system">System ID of the base.</field>
      <field type="uint8_t" name="target_component">Component ID of the base (or 0 for any).</field>
      <field type="uint16_t[3]" name="servo_pwm_us" units="us">Pulse width of each servo output (50 Hz); 0: no pulses (the pin held low).</field>
      <field type="uint8_t" name="relay_mask" display="bitmask">Relay outputs: bit i on (pin high) for relay i, 0..3.</field>
    </message>
  </messages>
</mavlink>
