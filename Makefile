# facemorph: the two commands of the README.
#   make demo   set everything up, then run the main job on an embedded default
#   make test   set everything up, then run the whole test suite
# Both are idempotent: each step checks what is there and only does what is missing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.facemorph-installed
DEMO_DIR ?= facemorph-demo

.PHONY: demo test setup system-packages models node-tools blender lint clean-venv

demo: setup
	$(BIN)/facemorph demo -o $(DEMO_DIR)

test: setup
	$(BIN)/python -m pytest

setup: system-packages $(STAMP) models node-tools blender

system-packages:
	@bash scripts/install_system_packages.sh

$(BIN)/python:
	$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "facemorph needs Python >= 3.11, found " + sys.version)'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Re-installs only when the package metadata changes.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test,openvino,batch]'
	@touch $(STAMP)

# Builds the ONNX models into the cache (outside git) once; later runs only verify the hashes.
models: $(STAMP)
	$(BIN)/facemorph models

# The Khronos glTF-Validator for the export tests (npm; exact version pinned in tools/package.json).
node-tools: tools/node_modules/gltf-validator/package.json

tools/node_modules/gltf-validator/package.json: tools/package.json
	cd tools && npm install --no-audit --no-fund --no-package-lock --silent

# Blender as a Python module, for the export test that imports a GLB in Blender. bpy 5.0 needs
# Python 3.11 and numpy < 2 (it clashes with the main venv's OpenCV), so it gets a venv of its own.
BLENDER_VENV := .venv-blender
BLENDER_PY ?= $(shell command -v python3.11 || command -v python3)
blender: $(BLENDER_VENV)/.installed

$(BLENDER_VENV)/.installed:
	$(BLENDER_PY) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(BLENDER_VENV)/bin/python -m pip install --quiet "bpy==5.0.*" "numpy<2"
	@touch $@

lint: setup
	$(BIN)/ruff check .

clean-venv:
	rm -rf $(VENV)
