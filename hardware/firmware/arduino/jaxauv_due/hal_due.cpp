// hal.h on the Arduino Due (SAM3X8E, 3.3 V I/O): SerialUSB (native port), Adafruit_BNO055 on I2C,
// three ultrasonic rangers fired round-robin with their echoes timed by pin-change interrupts,
// 8-bit PWM to the pump drivers, the hardware watchdog and a flash-backed gains block.
#include <Arduino.h>
#include <Wire.h>
#include <Adafruit_Sensor.h>
#include <Adafruit_BNO055.h>
#include <DueFlashStorage.h>

#include "hal_due.h"

extern "C" {
#include "src/hal.h"
#include "src/jaxauv_protocol.h"
}

// ---- wiring (edit to match the vehicle) ----
static const uint8_t PUMP_PINS[7] = {2, 3, 4, 5, 6, 7, 8};      // PWM to the pump drivers, J1..J7
static const uint8_t TRIG_PINS[3] = {22, 24, 26};                // sonar triggers Da, Db, Dc
static const uint8_t ECHO_PINS[3] = {23, 25, 27};                // echoes, through 5 V -> 3.3 V dividers
static const float SOUND_SPEED_MPS = 1481.0f;                    // water; a parameter, not a constant
static const uint32_t ECHO_TIMEOUT_US = 38000;                   // no echo after this
static const uint32_t IMU_PERIOD_MS = 100;
static const uint32_t FLASH_ADDR = 0;                            // offset in DueFlashStorage's area

static Adafruit_BNO055 bno(55, 0x28);
static DueFlashStorage flash;
static bool imu_ok;

// ---- IMU: read in hal_due_service(), at most once a period; the control step only copies ----
static float imu_att[3], imu_rates[3], imu_accel[3], imu_ref[3];
static uint8_t imu_calib;
static bool imu_fresh, imu_have_ref;
static uint32_t imu_last_ms;

static void imu_poll() {
  if (!imu_ok || millis() - imu_last_ms < IMU_PERIOD_MS) return;
  imu_last_ms = millis();
  // BNO055 Euler: x = heading, y = roll, z = pitch [deg]; gyro [deg/s]; linear acceleration [m/s^2].
  // The axes are the chip's: remap (bno.setAxisRemap / setAxisSign) to the body frame (x forward,
  // y starboard, z down) for the way the board is mounted.
  imu::Vector<3> e = bno.getVector(Adafruit_BNO055::VECTOR_EULER);
  imu::Vector<3> g = bno.getVector(Adafruit_BNO055::VECTOR_GYROSCOPE);
  imu::Vector<3> a = bno.getVector(Adafruit_BNO055::VECTOR_LINEARACCEL);
  const float d2r = 0.017453292f;
  float att[3] = {(float)e.y() * d2r, (float)e.z() * d2r, (float)e.x() * d2r};
  if (!imu_have_ref) {  // the reset: readings are relative to the attitude at start (the operator declares it)
    for (int i = 0; i < 3; i++) imu_ref[i] = att[i];
    imu_have_ref = true;
  }
  for (int i = 0; i < 3; i++) imu_att[i] = att[i] - imu_ref[i];
  imu_rates[0] = (float)g.x() * d2r; imu_rates[1] = (float)g.y() * d2r; imu_rates[2] = (float)g.z() * d2r;
  imu_accel[0] = (float)a.x(); imu_accel[1] = (float)a.y(); imu_accel[2] = (float)a.z();
  uint8_t sys, gyr, acc, mag;
  bno.getCalibration(&sys, &gyr, &acc, &mag);
  imu_calib = (uint8_t)((sys << 6) | (gyr << 4) | (acc << 2) | mag);
  imu_fresh = true;
}

// ---- sonars: one ping per service call when the last has finished, round-robin ----
static volatile uint32_t echo_start_us[3], echo_width_us[3];
static volatile bool echo_done[3];
static uint16_t range_mm[3] = {JAXAUV_NO_ECHO, JAXAUV_NO_ECHO, JAXAUV_NO_ECHO};
static uint8_t ping_index;
static uint32_t ping_us;
static bool pinging;

static void echo_isr(int i) {
  if (digitalRead(ECHO_PINS[i])) echo_start_us[i] = micros();
  else { echo_width_us[i] = micros() - echo_start_us[i]; echo_done[i] = true; }
}
static void echo0() { echo_isr(0); }
static void echo1() { echo_isr(1); }
static void echo2() { echo_isr(2); }

static void sonar_poll() {
  uint8_t i = ping_index;
  if (pinging) {
    if (echo_done[i]) {
      // there and back: range = c t / 2 [mm] = t [us] * c [m/s] / 2000
      float mm = (float)echo_width_us[i] * SOUND_SPEED_MPS / 2000.0f;
      range_mm[i] = mm < 65534.0f ? (uint16_t)(mm + 0.5f) : JAXAUV_NO_ECHO;
    } else if (micros() - ping_us > ECHO_TIMEOUT_US) {
      range_mm[i] = JAXAUV_NO_ECHO;
    } else {
      return;  // still listening
    }
    pinging = false;
    ping_index = (uint8_t)((i + 1) % 3);
    return;
  }
  i = ping_index;
  echo_done[i] = false;
  digitalWrite(TRIG_PINS[i], HIGH);
  delayMicroseconds(10);
  digitalWrite(TRIG_PINS[i], LOW);
  ping_us = micros();
  pinging = true;
}

void hal_due_begin() {
  SerialUSB.begin(115200);  // the native port ignores the baud; never 1200 (the erase trigger)
  for (int j = 0; j < 7; j++) { pinMode(PUMP_PINS[j], OUTPUT); analogWrite(PUMP_PINS[j], 0); }
  for (int i = 0; i < 3; i++) { pinMode(TRIG_PINS[i], OUTPUT); digitalWrite(TRIG_PINS[i], LOW); pinMode(ECHO_PINS[i], INPUT); }
  attachInterrupt(digitalPinToInterrupt(ECHO_PINS[0]), echo0, CHANGE);
  attachInterrupt(digitalPinToInterrupt(ECHO_PINS[1]), echo1, CHANGE);
  attachInterrupt(digitalPinToInterrupt(ECHO_PINS[2]), echo2, CHANGE);
  imu_ok = bno.begin(OPERATION_MODE_NDOF);
  if (imu_ok) bno.setExtCrystalUse(true);
}

void hal_due_service() {
  imu_poll();
  sonar_poll();
}

extern "C" {

uint32_t hal_millis(void) { return millis(); }

int hal_serial_read(uint8_t *buf, int max) {
  int n = 0;
  while (n < max && SerialUSB.available() > 0) buf[n++] = (uint8_t)SerialUSB.read();
  return n;
}

void hal_serial_write(const uint8_t *buf, int n) { SerialUSB.write(buf, (size_t)n); }

void hal_pumps(const float duty[7]) {
  // the stock core's analogWrite is 8-bit PWM at 1 kHz whatever analogWriteResolution says
  for (int j = 0; j < 7; j++) {
    float d = duty[j] < 0.0f ? 0.0f : (duty[j] > 1.0f ? 1.0f : duty[j]);
    analogWrite(PUMP_PINS[j], (int)(d * 255.0f + 0.5f));
  }
}

int hal_imu_read(float attitude[3], float rates[3], float accel[3], uint8_t *calibration) {
  for (int i = 0; i < 3; i++) { attitude[i] = imu_att[i]; rates[i] = imu_rates[i]; accel[i] = imu_accel[i]; }
  *calibration = imu_calib;
  bool fresh = imu_fresh;
  imu_fresh = false;
  return fresh ? 1 : 0;
}

int hal_sonar_read(uint16_t out[3]) {
  for (int i = 0; i < 3; i++) out[i] = range_mm[i];
  return 1;
}

int hal_flash_read(uint8_t *block, uint32_t n) {
  for (uint32_t i = 0; i < n; i++) block[i] = flash.read(FLASH_ADDR + i);
  return 1;  // the gains store checks magic, version and CRC
}

int hal_flash_write(const uint8_t *block, uint32_t n) {
  return flash.write(FLASH_ADDR, (byte *)block, n) ? 1 : 0;
}

void hal_watchdog_kick(void) { watchdogReset(); }

}  // extern "C"
