# eha_joint — the targets here are exactly what the README and CI run.
#
#   make demo    set up .venv, run the demo, write its outputs under runs/demo/
#   make test    set up .venv (and .venv-colcon for test/test_colcon.py, faketime for the
#                clock-offset test), run every test
#   make test-unit   the pure tier only (no DDS, nothing slow): the edit-test loop, <= 60 s
#   make bench   measure the loop against its limits (JSON)
#
# `make venv` is idempotent: a stamp file records a finished install and is redone only when
# setup.py, setup.cfg, package.xml or this Makefile change.  pip's output goes to a log that is
# printed only when the install fails.

SHELL := /bin/bash
.DEFAULT_GOAL := help

# python3.11 if there is one, else python3 (which must then be 3.11).
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3 2>/dev/null)

VENV  := .venv
VPY   := $(VENV)/bin/python
STAMP := $(VENV)/.eha-installed

COLCON_VENV  := .venv-colcon
COLCON_STAMP := $(COLCON_VENV)/.eha-installed

# ROS 2 Jazzy from the ros-jazzy-* wheels, pinned exactly (unprefixed ros-* names are newer distros).
ROS_PINS := ros-jazzy-rclpy==7.1.6 ros-jazzy-rmw-fastrtps-cpp==8.4.3 ros-jazzy-common-interfaces==5.3.6
# Versions as pip reported installing them with the pins above (never from `pip freeze`).
PY_PINS := numpy==2.4.6 PyYAML==6.0.4 mcap==1.6.0 rosbags==0.11.9 matplotlib==3.11.2 \
           pytest==9.2.0 pytest-timeout==2.4.0 pytest-xdist==3.8.0 execnet==2.1.2 \
           pytest-rerunfailures==16.7
# colcon lives in its own venv so it does not disturb .venv; `setup.py install` needs setuptools < 80.
COLCON_PINS := colcon-common-extensions==0.3.0 ros-jazzy-ament-package==0.16.4 'setuptools<80'

PIP := -m pip --disable-pip-version-check --no-input install -q

.PHONY: help venv colcon-venv test-tools test-setup demo test test-unit bench

help:
	@echo 'make demo   - set up .venv and run the demo (outputs in runs/demo/)'
	@echo 'make test   - set up .venv and .venv-colcon, run every test'
	@echo 'make test-unit - the pure tier: no ROS processes, nothing slow (markers: pytest.ini)'
	@echo 'make bench  - measure the loop against its limits (JSON)'
	@echo 'make venv   - only create/update .venv'

# $(call check_python,PY): fail unless PY is CPython 3.11.
check_python = $(1) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || \
	{ echo "error: $(1) is not Python 3.11 (set PYTHON=/path/to/python3.11, or remove a stale venv)" >&2; exit 1; }

venv: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml Makefile
	@set -e; \
	if [ -z "$(PYTHON)" ]; then echo 'error: no python3.11 or python3 on PATH' >&2; exit 1; fi; \
	if [ ! -x $(VPY) ]; then \
		$(call check_python,$(PYTHON)); \
		echo "creating $(VENV) with $(PYTHON)"; \
		$(PYTHON) -m venv $(VENV); \
	fi; \
	$(call check_python,$(VPY)); \
	echo "installing ROS 2 Jazzy wheels, dependencies and eha_joint (editable) into $(VENV) ..."; \
	if ! $(VPY) $(PIP) $(ROS_PINS) $(PY_PINS) -e . > $(VENV)/pip.log 2>&1; then \
		cat $(VENV)/pip.log >&2; echo "error: pip install failed (log: $(VENV)/pip.log)" >&2; exit 1; \
	fi; \
	touch $@

# Soft: if colcon cannot be installed, test/test_colcon.py is skipped and says why.
colcon-venv: $(COLCON_STAMP)

$(COLCON_STAMP): Makefile
	@if [ -z "$(PYTHON)" ]; then echo 'warning: no python3 on PATH; colcon tests will be skipped' >&2; exit 0; fi; \
	if [ ! -x $(COLCON_VENV)/bin/python ]; then $(PYTHON) -m venv $(COLCON_VENV) || exit 0; fi; \
	echo "installing colcon into $(COLCON_VENV) ..."; \
	if $(COLCON_VENV)/bin/python $(PIP) $(COLCON_PINS) > $(COLCON_VENV)/pip.log 2>&1; then \
		touch $@; \
	else \
		tail -n 20 $(COLCON_VENV)/pip.log >&2; \
		echo "warning: could not install colcon (log: $(COLCON_VENV)/pip.log); test_colcon will be skipped" >&2; \
	fi

# Soft: the system tools some tests use (Debian packages): libfaketime for
# test/test_ros_clock_offset.py.  Installed with apt-get when it is missing and we are root;
# otherwise that test is skipped and says why.
FAKETIME_LIB := /usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1
test-tools:
	@if [ ! -e $(FAKETIME_LIB) ]; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
			echo "installing faketime with apt-get ..."; \
			(DEBIAN_FRONTEND=noninteractive apt-get install -y -qq faketime >/dev/null 2>&1 || \
			 { apt-get update -qq >/dev/null 2>&1 && \
			   DEBIAN_FRONTEND=noninteractive apt-get install -y -qq faketime >/dev/null 2>&1; }) || \
			echo 'warning: could not install faketime; test_ros_clock_offset will be skipped' >&2; \
		else \
			echo 'warning: no libfaketime and no apt-get as root; test_ros_clock_offset will be skipped' >&2; \
		fi; \
	fi

# The offline reference run (no ROS), then the three nodes in real time at 1 kHz with the
# recorder; `eha run` writes the bag and its report (metrics.json, figure.png) and prints the paths.
demo: venv
	@rm -rf runs/demo && mkdir -p runs/demo
	$(VENV)/bin/eha sim --params config/eha.yaml --case 1 --plot runs/demo/offline.png
	$(VENV)/bin/eha run --params config/eha.yaml --mode realtime --case 1 --duration 5 \
		--realtime-priority 50 --bag runs/demo/bag

# Every test.  EHA_REQUIRE_ROS=1: a test skipped because an import failed (rclpy, rosbags, ...)
# fails instead (test/conftest.py), so a broken install cannot pass as skips.  The tests whose
# verdict times nothing (the pure ones and the ROS ones, each in a domain of its own) run in
# three pytest-xdist workers (a ROS test waits on discovery and processes much of its time:
# 3 workers take 140 s where 2 take 180 s on the 2-core VM); the realtime ones one at a time,
# since their 1 kHz loops need the cores.  EHA_RERUN_ROS=1: a failed ROS or realtime test is
# run again, up to twice, 5 s apart (colcon test's --retest-until-pass 2; the summary counts
# the re-runs and shows each one's failure); a pure test never is.  The three set-ups run
# side by side.
test: test-setup
	EHA_REQUIRE_ROS=1 EHA_RERUN_ROS=1 $(VPY) -m pytest -q -n 3 --dist worksteal -m 'not realtime' test
	EHA_REQUIRE_ROS=1 EHA_RERUN_ROS=1 $(VPY) -m pytest -q -m 'realtime' test

test-setup:
	@$(MAKE) --no-print-directory -j3 venv colcon-venv test-tools

# The pure tier (markers in pytest.ini): no rclpy/DDS processes, no test over a few seconds.
test-unit: venv
	$(VPY) -m pytest -q -n 2 -m 'not ros and not slow and not realtime' test

bench: venv
	$(VENV)/bin/eha bench --json
