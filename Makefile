# rigsplat: `make demo` (set up, then run the main job on the embedded data), `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
export FASTRTPS_DEFAULT_PROFILES_FILE ?= $(CURDIR)/config/fastdds_profile.xml
export FASTDDS_DEFAULT_PROFILES_FILE  ?= $(FASTRTPS_DEFAULT_PROFILES_FILE)
OUT    ?= out

.PHONY: setup demo test test-fast readme bench bench-state bench-sim bench-transport bench-raster bench-slam bench-ablation bench-profile bench-suite bench-live bench-cameras bench-tracking bench-stations bags clean

setup:
	@VENV=$(VENV) scripts/setup.sh

demo: setup
	@$(PY) -m rigsplat.cli launch --bag bags/sample_room3_160x120 --lockstep --out $(OUT)/demo --overwrite

test: setup
	@$(VENV)/bin/ruff check .
	@$(PY) -m pytest -q --durations=15

# For development: no DDS tests, no benchmark or whole-run tests (pytest -m "not dds and not slow";
# 646 tests in 2.5 min on 2 cores, measured). CI runs `make test`.
test-fast: setup
	@$(VENV)/bin/ruff check .
	@$(PY) -m pytest -q -m "not dds and not slow"

# The README's parameter tables (from the nodes' declarations) and measured figures (from
# bench/results/*.json); tests/test_parameters.py and tests/test_readme_figures.py fail when stale.
readme: setup
	$(PY) scripts/parameter_tables.py
	$(PY) scripts/readme_figures.py

bench: bench-state bench-sim bench-transport bench-raster bench-slam bench-ablation bench-profile bench-suite bench-live bench-cameras bench-tracking bench-stations

bench-sim: setup
	$(PY) -m bench.bench_sim

# What the save before each acknowledged frame costs at the end of a 320x240 turn.
bench-state: setup
	$(PY) -m bench.bench_state

bench-transport: setup
	$(PY) -m bench.bench_transport

bench-raster: setup
	$(PY) -m bench.bench_raster

# The whole turn on room3, office3, room3n1, office3n1 at 320x240, rigsplat and the
# SplaTAM-like baseline: about 3.6 s a frame alone (bench/results/profile.json), so well over an hour.
bench-slam: setup
	$(PY) -m bench.bench_slam

bench-ablation: setup
	$(PY) -m bench.bench_ablation

# Where the time of a SLAM frame goes: room3 at 320x240, the first 40 frames, loop closure on;
# seconds per frame by stage, render calls and sizes, peak RSS (bench/results/profile.json).
# Other runs: make bench-profile PROFILE_ARGS="--sequence bags/sample_room3_160x120 --threads 1".
bench-profile: setup
	$(PY) -m bench.bench_profile $(PROFILE_ARGS)

# The node suite's speed on the demo bag: `rigsplat run` (offline), `rigsplat launch --lockstep`
# alone, and the launch beside one competing single-threaded process (bench/results/suite.json).
# Other runs: make bench-suite SUITE_ARGS="--repeats 3 --node-threads default 2".
bench-suite: setup
	$(PY) -m bench.bench_suite $(SUITE_ARGS)

# Real time against offline (bench/results/live.json): whole turns at 3 frames a second (9
# degrees/s) and 15 (45 degrees/s), a free-running encoder (one reading a frame period, none at
# an image's stamp), `rigsplat launch --bag` without --lockstep beside `rigsplat run`; about
# 15 minutes a sequence. Other sequences: python -m bench.bench_live DIR [...].
# The SLAM through real cameras (own clocks, exposure, vignetting, noise, JPEG) against ideal
# ones, whole turns at 320x240 (bench/results/cameras.json): about an hour.
bench-cameras: setup
	$(PY) -m bench.bench_cameras $(CAMERAS_ARGS)

bench-live: setup
	$(PY) -m rigsplat.cli sim --scene office --deg 3 --noise n1 --fps 3 --rig-arm 0.1 --out $(OUT)/live/office3n1_fps3 --overwrite
	$(PY) -m rigsplat.cli sim --scene room --deg 3 --noise n1 --fps 15 --rig-pitch 30 --out $(OUT)/live/room3n1_fps15 --overwrite
	$(PY) -m bench.bench_live $(OUT)/live/office3n1_fps3 $(OUT)/live/room3n1_fps15 --save

# Tracking alone (no map) over whole turns, against the truth and the bare encoder
# (bench/results/tracking.json): a few minutes.
bench-tracking: setup
	$(PY) -m rigsplat.cli sim --scene room --deg 3 --noise n1 --out $(OUT)/tracking/room3n1 --overwrite
	$(PY) -m rigsplat.cli sim --scene office --deg 3 --noise n1 --rig-arm 0.1 --out $(OUT)/tracking/office3n1 --overwrite
	$(PY) -m bench.bench_tracking $(OUT)/tracking/room3n1 $(OUT)/tracking/office3n1 --save

# Surveys of three stations 1.5 m apart, without odometry, into one map (bench/results/stations.json):
# about 30 minutes.
bench-stations: setup
	$(PY) -m bench.bench_stations $(STATIONS_ARGS)

# Regenerates the sample and demo bags in bags/ (deterministic: fixed seeds).
bags: setup
	$(PY) scripts/make_bags.py

clean:
	rm -rf build $(OUT) .pytest_cache
