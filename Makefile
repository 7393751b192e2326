# physhmr: two entry points that set everything up themselves.
#   make demo   - the synthetic demo (no camera, no shared data)
#   make test   - the test suite
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test venv gl bench clean tflite-ref

# original BlazePose tflite files: the reference of the ONNX parity test (Apache-2.0, from PyPI's
# mediapipe==0.10.21 wheel); best effort — without them that one test skips with its reason
TFLITE_DIR ?= $(HOME)/.cache/physhmr/blazepose_tflite

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[train,dev]"
	@touch $(STAMP)

venv: $(STAMP)

# offscreen rendering libraries (Debian/Ubuntu); skipped when already present or not root
gl:
	@if ! ldconfig -p | grep -q libEGL_mesa || ! ldconfig -p | grep -q libOSMesa; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; \
	  else echo "note: install libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri for offscreen rendering"; fi; \
	fi

demo: gl $(STAMP)
	$(BIN)/physhmr demo --out out/demo

$(TFLITE_DIR)/pose_landmark_full.tflite: | $(STAMP)
	-@mkdir -p $(TFLITE_DIR)/wheel && \
	  $(BIN)/python -m pip download -q --no-deps mediapipe==0.10.21 -d $(TFLITE_DIR)/wheel && \
	  $(BIN)/python tools/convert_blazepose.py --wheel $(TFLITE_DIR)/wheel/mediapipe-0.10.21-*.whl --extract-tflite $(TFLITE_DIR); \
	  rm -rf $(TFLITE_DIR)/wheel

tflite-ref: $(TFLITE_DIR)/pose_landmark_full.tflite

test: gl $(STAMP) tflite-ref
	$(BIN)/python -m pytest -p no:cacheprovider

bench: $(STAMP)
	$(BIN)/python bench/sim.py

clean:
	rm -rf $(VENV) out
