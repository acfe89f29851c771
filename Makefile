# Every target but clean creates or reuses .venv (see .ci/bootstrap) before it runs.
VENV ?= .venv
PY := $(VENV)/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export RMW_IMPLEMENTATION := rmw_fastrtps_cpp
export ROS_LOG_DIR ?= $(CURDIR)/build/ros_log
export FASTRTPS_DEFAULT_PROFILES_FILE ?= $(CURDIR)/config/fastdds_shm.xml
# .venv is whole on its own: a sourced ROS install's paths would mix its packages (another
# Python's, another build of rclpy and tf2_msgs) into it, and its tf2_msgs would stand in for
# the one the bootstrap builds into .venv, missing in the next shell.
unexport PYTHONPATH AMENT_PREFIX_PATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH LD_LIBRARY_PATH

.PHONY: venv demo test lint bench clean

venv:
	@VENV=$(VENV) bash .ci/bootstrap

demo: venv
	$(PY) -m cross_pcr_ros.demo

lint: venv
	$(VENV)/bin/ruff check cross_pcr_ros test setup.py launch

test: venv lint
	$(PY) -m pytest -q test

BENCH_STAMP := $(VENV)/.cross_pcr_ros-bench-installed

bench: venv $(BENCH_STAMP)
	$(PY) -m cross_pcr_ros.cli bench --output-dir docs
	$(PY) -m cross_pcr_ros.cli scaling --output-dir docs
	$(PY) -m cross_pcr_ros.cli calibration-bench --output-dir docs
	$(PY) -m cross_pcr_ros.cli motion-bench --output-dir docs
	$(PY) -m cross_pcr_ros.cli node-bench --output-dir docs

# The bench's extra packages; reinstalled only when requirements-bench.txt changes.
$(BENCH_STAMP): requirements-bench.txt | venv
	$(VENV)/bin/pip install -q --disable-pip-version-check -r requirements-bench.txt
	touch $@

clean:
	rm -rf build install log .pytest_cache .ruff_cache
