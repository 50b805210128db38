# Base firmware for the Arduino Mega 2560, built with arduino-mk (Debian package paths by default).
#
#   make -C firmware              build build/rover_base.{elf,hex}, print flash/RAM use
#   make -C firmware size-report  print flash/RAM use of the built ELF (avr-size)
#   make -C firmware host-test    compile the logic with the host g++ and run its unit tests
#   make -C firmware sim          build the simavr harness (build-sim/rover-base-sim)
#   make -C firmware upload       flash a board (arduino-mk; set MONITOR_PORT)
#
# The MAVLink C headers are generated into build-mavlink/c/ from ../dialect/rover_base.xml, with the
# Python that has pymavlink (PYTHON=..., default: the project's .venv if present, else python3).
# In a fresh clone, run `./dev test` once first (it installs the Debian packages and makes .venv);
# without them this stops with one line saying so.

FIRMWARE_DIR := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
REPO_DIR := $(patsubst %/,%,$(dir $(FIRMWARE_DIR)))

ARDUINO_DIR ?= /usr/share/arduino
ARDMK_DIR ?= /usr/share/arduino
AVR_TOOLS_DIR ?= /usr
BOARD_TAG = mega
BOARD_SUB = atmega2560
ARDUINO_VERSION = 10819
TARGET = rover_base
OBJDIR = $(FIRMWARE_DIR)/build
ARDUINO_LIBS =
ARDUINO_QUIET = 1

ifneq ($(wildcard $(REPO_DIR)/.venv/bin/python),)
PYTHON ?= $(REPO_DIR)/.venv/bin/python
else
PYTHON ?= python3
endif

DIALECT_XML = $(REPO_DIR)/dialect/rover_base.xml
GENERATOR = $(REPO_DIR)/dialect/generate.py
MAVLINK_DIR = $(FIRMWARE_DIR)/build-mavlink/c
MAVLINK_STAMP = $(MAVLINK_DIR)/.stamp

# DECIMAL_DIG: arduino-core 1.8.7 with gcc-avr 5.4 fails without it. Serial buffers: a full burst of
# motor commands fits the RX ring, a heartbeat plus a status fits the TX ring.
CPPFLAGS += -DDECIMAL_DIG=__DECIMAL_DIG__ -DARDUINO_AVR_MEGA2560 -I$(MAVLINK_DIR) \
	-DSERIAL_RX_BUFFER_SIZE=256 -DSERIAL_TX_BUFFER_SIZE=128

.DEFAULT_GOAL := firmware

ifeq ($(wildcard $(ARDMK_DIR)/Arduino.mk),)
$(error arduino-mk is not installed ($(ARDMK_DIR)/Arduino.mk): run tools/install-debian-deps.sh, or ./dev test, first)
endif
include $(ARDMK_DIR)/Arduino.mk

.PHONY: firmware size-report host-test sim clean-all

firmware: all size-report

size-report: $(TARGET_ELF)
	@$(SIZE) --mcu=$(MCU) -C $(TARGET_ELF)

# Every local object needs the generated headers first.
$(LOCAL_OBJS): $(MAVLINK_STAMP)

$(MAVLINK_STAMP): $(DIALECT_XML) $(GENERATOR)
	$(PYTHON) $(GENERATOR) --lang C --out $(MAVLINK_DIR) >/dev/null
	touch $@

# ---- host unit tests: the same logic sources, host g++ ----
HOST_DIR = $(FIRMWARE_DIR)/build-host
HOST_CXX ?= g++
HOST_CXXFLAGS ?= -std=c++11 -O1 -g -Wall -Wextra -Werror -Wno-address-of-packed-member \
	-fsanitize=address,undefined -fno-sanitize-recover=all
HOST_TEST_SRCS = test/test_base_logic.cpp test/test_base_proto.cpp test/test_main.cpp base_logic.cpp base_proto.cpp
HOST_TEST_BIN = $(HOST_DIR)/test_base

$(HOST_TEST_BIN): $(HOST_TEST_SRCS) base_logic.h base_proto.h mavlink_config.h test/check.h $(MAVLINK_STAMP)
	@mkdir -p $(HOST_DIR)
	$(HOST_CXX) $(HOST_CXXFLAGS) -I$(FIRMWARE_DIR) -I$(MAVLINK_DIR) -o $@ $(HOST_TEST_SRCS)

host-test: $(HOST_TEST_BIN)
	$(HOST_TEST_BIN)

# ---- simavr harness ----
sim:
	$(MAKE) -C $(FIRMWARE_DIR)/sim

clean-all: clean
	rm -rf $(FIRMWARE_DIR)/build-mavlink $(HOST_DIR)
	$(MAKE) -C $(FIRMWARE_DIR)/sim clean
