/*
 * rover_base.ino - Arduino Mega 2560 motor base for the GPS waypoint rover.
 *
 * The hardware side only: serial bytes to BaseProto, pins and timers from BaseLogic's outputs,
 * the ADC, the e-stop interrupt and the AVR hardware watchdog. All decisions (watchdog, kill
 * latch, ramp, validation) live in base_logic.cpp, which the host unit tests compile too.
 * Pin map: pins.h and docs/hardware.md. Built by `make -C firmware` (arduino-mk).
 *
 * arduino-mk adds no prototypes to .ino files: every function is defined before it is used.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "base_logic.h"
#include "base_proto.h"
#include "pins.h"

using namespace rover_base;

static const uint32_t LINK_BAUD = 115200;
static const uint16_t PWM_TOP = 999; /* 16 MHz / (999 + 1) = 16 kHz; OCR4x = per mille */
static const uint16_t ANALOG_PERIOD_MS = 100;
static const uint16_t SERVO_PWM_TOP = 39999; /* 16 MHz / 8 / (39999 + 1) = 50 Hz; 2 counts per us */

static_assert(PIN_LEFT_PWM == 6 && PIN_RIGHT_PWM == 7, "PWM is wired to OC4A (D6) and OC4B (D7)");
static_assert(PWM_TOP + 1 == OUTPUT_MAX_PERMILLE, "one PWM count per mille");
static_assert(PIN_SERVO1 == 46 && PIN_SERVO2 == 45 && PIN_SERVO3 == 44, "servos are wired to OC5A..OC5C (D46..D44)");
static_assert(SERVO_COUNT == 3 && RELAY_COUNT == 4, "three servo pins, four relay pins");

static BaseLogic logic;
static BaseProto proto(logic);
static uint8_t tx_buf[MAVLINK_MAX_PACKET_LEN];
static volatile bool estop_edge = false;
static int16_t applied_left = 1; /* differs from any first output so the first apply writes pins */
static int16_t applied_right = 1;
static bool applied_enable = false; /* setup() drives the enable pin low */
static uint16_t applied_servo_us[SERVO_COUNT] = {0, 0, 0}; /* servo_init() leaves every servo off */
static uint8_t applied_relays = 0;
static const uint8_t RELAY_PORT_MASK = 0x0F << PIN_RELAY0_BIT;
static uint32_t next_analog_ms = 0;

/* MCUSR survives only until someone clears it; capture it before main() and disable the watchdog,
 * which stays armed (at its shortest period) after a watchdog reset. */
uint8_t mcusr_at_boot __attribute__((section(".noinit")));
void capture_reset_cause(void) __attribute__((naked, used, section(".init3")));
void capture_reset_cause(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

static uint8_t reset_cause_bits(uint8_t mcusr)
{
    uint8_t cause = 0;
    if (mcusr & _BV(PORF)) {
        cause |= 1; /* BASE_RESET_CAUSE_POWER_ON */
    }
    if (mcusr & _BV(EXTRF)) {
        cause |= 2; /* BASE_RESET_CAUSE_EXTERNAL */
    }
    if (mcusr & _BV(BORF)) {
        cause |= 4; /* BASE_RESET_CAUSE_BROWN_OUT */
    }
    if (mcusr & _BV(WDRF)) {
        cause |= 8; /* BASE_RESET_CAUSE_WATCHDOG */
    }
    return cause;
}

/* Motor outputs off at the pins, without going through the logic: used by the e-stop ISR. */
static void outputs_off_now(void)
{
    TCCR4A &= ~(_BV(COM4A1) | _BV(COM4A0) | _BV(COM4B1) | _BV(COM4B0));
    PORTH &= ~(_BV(PIN_LEFT_PWM_BIT) | _BV(PIN_RIGHT_PWM_BIT));
    PORTA &= ~(_BV(PIN_MOTOR_ENABLE_BIT) | RELAY_PORT_MASK);
    TCCR5A &= ~(_BV(COM5A1) | _BV(COM5A0) | _BV(COM5B1) | _BV(COM5B0) | _BV(COM5C1) | _BV(COM5C0));
    PORTL &= ~(_BV(PIN_SERVO1_BIT) | _BV(PIN_SERVO2_BIT) | _BV(PIN_SERVO3_BIT));
}

static void estop_isr(void)
{
    estop_edge = true;
    outputs_off_now(); /* the loop then sees the kill and writes the same neutral state */
}

static void pwm_init(void)
{
    TCCR4A = 0;
    TCCR4B = 0;
    TCNT4 = 0;
    ICR4 = PWM_TOP;
    OCR4A = 0;
    OCR4B = 0;
    /* Fast PWM with TOP = ICR4 (mode 14), no prescaler; compare outputs connected per channel. */
    TCCR4A = _BV(WGM41);
    TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS40);
    digitalWrite(PIN_LEFT_PWM, LOW);
    digitalWrite(PIN_RIGHT_PWM, LOW);
    pinMode(PIN_LEFT_PWM, OUTPUT);
    pinMode(PIN_RIGHT_PWM, OUTPUT);
}

/* duty 0: compare output disconnected and pin low (fast PWM would still give a 1-count spike). */
static void pwm_write_left(uint16_t duty)
{
    if (duty == 0) {
        TCCR4A &= ~_BV(COM4A1);
        PORTH &= ~_BV(PIN_LEFT_PWM_BIT);
    } else {
        OCR4A = duty;
        TCCR4A |= _BV(COM4A1);
    }
}

static void pwm_write_right(uint16_t duty)
{
    if (duty == 0) {
        TCCR4A &= ~_BV(COM4B1);
        PORTH &= ~_BV(PIN_RIGHT_PWM_BIT);
    } else {
        OCR4B = duty;
        TCCR4A |= _BV(COM4B1);
    }
}

static void servo_init(void)
{
    TCCR5A = 0;
    TCCR5B = 0;
    TCNT5 = 0;
    ICR5 = SERVO_PWM_TOP;
    OCR5A = OCR5B = OCR5C = 0;
    /* Fast PWM with TOP = ICR5 (mode 14), clock / 8; compare outputs connected per servo when it has a pulse. */
    TCCR5A = _BV(WGM51);
    TCCR5B = _BV(WGM53) | _BV(WGM52) | _BV(CS51);
    PORTL &= ~(_BV(PIN_SERVO1_BIT) | _BV(PIN_SERVO2_BIT) | _BV(PIN_SERVO3_BIT));
    DDRL |= _BV(PIN_SERVO1_BIT) | _BV(PIN_SERVO2_BIT) | _BV(PIN_SERVO3_BIT);
    PORTA &= ~RELAY_PORT_MASK;
    DDRA |= RELAY_PORT_MASK;
}

/* Pulse width 0: compare output disconnected and the pin low (no pulses); else OCR5x = 2 counts per us. */
static void servo_write(uint8_t index, uint16_t pwm_us)
{
    static const uint8_t com_bit[SERVO_COUNT] = {COM5A1, COM5B1, COM5C1};
    static const uint8_t pin_bit[SERVO_COUNT] = {PIN_SERVO1_BIT, PIN_SERVO2_BIT, PIN_SERVO3_BIT};
    /* The e-stop ISR clears the same registers: read-modify-write them with interrupts off, or a write
     * could undo its cut. */
    noInterrupts();
    if (pwm_us == 0) {
        TCCR5A &= ~_BV(com_bit[index]);
        PORTL &= ~_BV(pin_bit[index]);
    } else {
        const uint16_t counts = static_cast<uint16_t>(pwm_us * 2U);
        if (index == 0) {
            OCR5A = counts;
        } else if (index == 1) {
            OCR5B = counts;
        } else {
            OCR5C = counts;
        }
        TCCR5A |= _BV(com_bit[index]);
    }
    interrupts();
}

static void apply_aux_outputs(void)
{
    for (uint8_t i = 0; i < SERVO_COUNT; ++i) {
        const uint16_t us = logic.servo_pwm_us(i);
        if (us != applied_servo_us[i]) {
            servo_write(i, us);
            applied_servo_us[i] = us;
        }
    }
    const uint8_t relays = logic.relay_mask();
    if (relays != applied_relays) {
        noInterrupts(); /* PORTA also holds the motor enable, which the e-stop ISR clears */
        PORTA = static_cast<uint8_t>((PORTA & ~RELAY_PORT_MASK) | ((relays << PIN_RELAY0_BIT) & RELAY_PORT_MASK));
        interrupts();
        applied_relays = relays;
    }
}

static void apply_outputs(uint32_t now_ms)
{
    const int16_t left = logic.left_permille();
    const int16_t right = logic.right_permille();
    const bool enable = logic.motor_enable();
    if (enable != applied_enable) {
        digitalWrite(PIN_MOTOR_ENABLE, enable ? HIGH : LOW);
        applied_enable = enable;
    }
    if (left != applied_left) {
        digitalWrite(PIN_LEFT_DIR, left >= 0 ? HIGH : LOW);
        pwm_write_left(static_cast<uint16_t>(left >= 0 ? left : -left));
        applied_left = left;
    }
    if (right != applied_right) {
        digitalWrite(PIN_RIGHT_DIR, right >= 0 ? HIGH : LOW);
        pwm_write_right(static_cast<uint16_t>(right >= 0 ? right : -right));
        applied_right = right;
    }
    const LedState led = logic.led(now_ms);
    digitalWrite(PIN_LED_RED, led.red ? HIGH : LOW);
    digitalWrite(PIN_LED_GREEN, led.green ? HIGH : LOW);
    digitalWrite(PIN_LED_BLUE, led.blue ? HIGH : LOW);
    apply_aux_outputs();
}

static int32_t adc_to_pin_mv(int raw)
{
    return static_cast<int32_t>(raw) * ADC_REF_MV / ADC_FULL_SCALE;
}

static int16_t current_ca_from_adc(int raw)
{
    /* 1 mV off the zero point = 1/CURRENT_MV_PER_A amps = 100/CURRENT_MV_PER_A cA. */
    const int32_t ca = (adc_to_pin_mv(raw) - CURRENT_ZERO_MV) * 100L / CURRENT_MV_PER_A;
    return static_cast<int16_t>(ca > 32767 ? 32767 : (ca < -32767 ? -32767 : ca));
}

static void read_analog(void)
{
    const int32_t battery_mv = adc_to_pin_mv(analogRead(PIN_BATTERY_ADC)) * BATTERY_DIVIDER_NUM / BATTERY_DIVIDER_DEN;
    const int16_t left_ca = current_ca_from_adc(analogRead(PIN_LEFT_CURRENT_ADC));
    const int16_t right_ca = current_ca_from_adc(analogRead(PIN_RIGHT_CURRENT_ADC));
    proto.set_measurements(static_cast<uint16_t>(battery_mv > 65535 ? 65535 : battery_mv), left_ca, right_ca);
}

static bool estop_input_active(void)
{
    noInterrupts();
    const bool edge = estop_edge;
    estop_edge = false;
    interrupts();
    return edge || digitalRead(PIN_ESTOP) == LOW;
}

void setup()
{
    pinMode(PIN_MOTOR_ENABLE, OUTPUT);
    digitalWrite(PIN_MOTOR_ENABLE, LOW);
    pinMode(PIN_LEFT_DIR, OUTPUT);
    pinMode(PIN_RIGHT_DIR, OUTPUT);
    pinMode(PIN_LED_RED, OUTPUT);
    pinMode(PIN_LED_GREEN, OUTPUT);
    pinMode(PIN_LED_BLUE, OUTPUT);
    pinMode(PIN_ESTOP, INPUT_PULLUP);
    pwm_init();
    servo_init();

    logic.reset(millis());
    proto.set_reset_cause(reset_cause_bits(mcusr_at_boot));
    attachInterrupt(digitalPinToInterrupt(PIN_ESTOP), estop_isr, FALLING);

    Serial.begin(LINK_BAUD);
    read_analog();
    wdt_enable(WDTO_250MS);
}

// Idle until the next interrupt: the millis() timer (every 1.024 ms), a received byte or the
// transmitter. Timers, the UART and PWM keep running in idle mode, so nothing is missed; a byte that
// arrived just before the sleep waits at most one timer tick. Less heat on the board, and simavr
// skips the sleeping cycles instead of emulating a busy loop (the firmware in SITL runs far faster).
static void idle_until_interrupt()
{
    set_sleep_mode(SLEEP_MODE_IDLE);
    sleep_enable();
    sleep_cpu();
    sleep_disable();
}

void loop()
{
    wdt_reset();
    const uint32_t now_ms = millis();

    logic.set_estop_input(now_ms, estop_input_active());
    int available = Serial.available();
    while (available-- > 0) {
        proto.feed(static_cast<uint8_t>(Serial.read()), now_ms);
    }
    logic.set_estop_input(now_ms, estop_input_active());
    logic.update(now_ms);
    apply_outputs(now_ms);

    if (static_cast<int32_t>(now_ms - next_analog_ms) >= 0) {
        next_analog_ms = now_ms + ANALOG_PERIOD_MS;
        read_analog();
    }
    uint16_t len;
    while ((len = proto.poll_tx(now_ms, tx_buf)) != 0) {
        Serial.write(tx_buf, len);
    }
    idle_until_interrupt();
}
