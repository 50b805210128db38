/*
 * pins.h - the base's pin map (Arduino Mega 2560). The one place pins are named.
 *
 * Each pin is given as its Arduino number (used by the sketch) and as its AVR port letter and bit
 * (used by the simavr harness in sim/, which reads and drives the port registers directly).
 * docs/hardware.md has the same map as a wiring table; keep the two in step.
 *
 * Plain C macros only: this header is included by the sketch, the host unit tests and the
 * harness, so it must not depend on Arduino.h.
 */
#ifndef ROVER_BASE_PINS_H
#define ROVER_BASE_PINS_H

/* Link to the companion: UART0 (the Mega's USB serial, /dev/ttyACM0 on the Pi), D0/D1. */

/* Motor PWM: Timer/Counter 4, fast PWM with TOP = ICR4 = 999 (16 kHz), OCR4x = per mille. */
#define PIN_LEFT_PWM 6 /* OC4A, PH3 */
#define PIN_LEFT_PWM_PORT 'H'
#define PIN_LEFT_PWM_BIT 3
#define PIN_RIGHT_PWM 7 /* OC4B, PH4 */
#define PIN_RIGHT_PWM_PORT 'H'
#define PIN_RIGHT_PWM_BIT 4

/* Motor direction (H-bridge DIR input): high = forward. */
#define PIN_LEFT_DIR 22 /* PA0 */
#define PIN_LEFT_DIR_PORT 'A'
#define PIN_LEFT_DIR_BIT 0
#define PIN_RIGHT_DIR 23 /* PA1 */
#define PIN_RIGHT_DIR_PORT 'A'
#define PIN_RIGHT_DIR_BIT 1

/* Motor enable (driver enable input or a contactor relay driver): high = enabled, low when killed. */
#define PIN_MOTOR_ENABLE 24 /* PA2 */
#define PIN_MOTOR_ENABLE_PORT 'A'
#define PIN_MOTOR_ENABLE_BIT 2

/* Hardware e-stop input: active low, internal pull-up; wireless e-stop relay contact to GND or an
 * RC receiver failsafe channel through a comparator. INT4 latches the kill without the main loop. */
#define PIN_ESTOP 2 /* INT4, PE4 */
#define PIN_ESTOP_PORT 'E'
#define PIN_ESTOP_BIT 4

/* Status light (URC signal): red autonomous, blue teleoperated, flashing green arrived.
 * Each drives a logic-level MOSFET switching the 12 V light; high = on. */
#define PIN_LED_RED 30 /* PC7 */
#define PIN_LED_RED_PORT 'C'
#define PIN_LED_RED_BIT 7
#define PIN_LED_GREEN 31 /* PC6 */
#define PIN_LED_GREEN_PORT 'C'
#define PIN_LED_GREEN_BIT 6
#define PIN_LED_BLUE 32 /* PC5 */
#define PIN_LED_BLUE_PORT 'C'
#define PIN_LED_BLUE_BIT 5

/* Auxiliary servo outputs (BASE_OUTPUTS; the companion's SERVO5..SERVO7): Timer/Counter 5 in fast PWM with
 * TOP = ICR5 = 39999 and clock / 8 (0.5 us a count, 20 ms = 50 Hz), OCR5x = pulse width in us x 2. Pulse width 0:
 * compare output off and the pin low (no pulses). */
#define PIN_SERVO1 46 /* OC5A, PL3 */
#define PIN_SERVO1_PORT 'L'
#define PIN_SERVO1_BIT 3
#define PIN_SERVO2 45 /* OC5B, PL4 */
#define PIN_SERVO2_PORT 'L'
#define PIN_SERVO2_BIT 4
#define PIN_SERVO3 44 /* OC5C, PL5 */
#define PIN_SERVO3_PORT 'L'
#define PIN_SERVO3_BIT 5

/* Relay outputs (BASE_OUTPUTS relay_mask; the companion's relays 0..3): high = on, each through a relay driver
 * (transistor or MOSFET with a flyback diode), never a relay coil straight on the pin. */
#define PIN_RELAY0 26 /* PA4 */
#define PIN_RELAY1 27 /* PA5 */
#define PIN_RELAY2 28 /* PA6 */
#define PIN_RELAY3 29 /* PA7 */
#define PIN_RELAY_PORT 'A'
#define PIN_RELAY0_BIT 4 /* relay i is bit PIN_RELAY0_BIT + i of PORTA */

/* Analog inputs (AVCC = 5 V reference, 10-bit). */
#define PIN_BATTERY_ADC 0 /* A0, PF0: battery through a 47k/10k divider */
#define PIN_LEFT_CURRENT_ADC 1 /* A1, PF1: left current sensor (ACS758-050B style) */
#define PIN_RIGHT_CURRENT_ADC 2 /* A2, PF2: right current sensor */

/* Analog scaling (see docs/hardware.md). */
#define ADC_REF_MV 5000L
#define ADC_FULL_SCALE 1024L
#define BATTERY_DIVIDER_NUM 57L /* (47k + 10k) / 10k */
#define BATTERY_DIVIDER_DEN 10L
#define CURRENT_ZERO_MV 2500L /* sensor output at 0 A (VCC / 2) */
#define CURRENT_MV_PER_A 40L  /* sensor sensitivity */

#endif /* ROVER_BASE_PINS_H */
