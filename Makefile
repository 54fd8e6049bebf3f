# Set-up and the two README commands. Everything is installed in ONE pip command: a later
# pip install of OpenCV or OpenEXR would silently upgrade numpy to 2.x and break `import bpy`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.colibridoc-installed
OUT    ?= out/demo

.PHONY: install demo test lint clean browser wheel-smoke

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install -e ".[all]"
	$(BIN)/python -c "import bpy, numpy; assert numpy.__version__ < '2', numpy.__version__"
	touch $(STAMP)

install: $(STAMP)

## The main job on embedded defaults: A. the shipped models (sha256 check, the learned perception on
## fresh 1280x720 renders, docking from rendered frames); B. a chain check (render a small dataset,
## a short CPU training of both networks, ONNX export, evaluation, noisy docking simulations).
demo: $(STAMP)
	PATH="$(abspath $(BIN)):$$PATH" OUT=$(OUT) scripts/demo.sh

lint: $(STAMP)
	$(BIN)/ruff check .

## Headless Chromium (Debian's package) for the live view's browser tests (tests/dock/view/test_view_browser.py).
browser:
	@command -v chromium >/dev/null 2>&1 || { SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; }

## The test suite (what CI runs): lint, then pytest. pytest exits 5 when it collects no test,
## which fails this target like any other failure.
test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q
	$(MAKE) --no-print-directory wheel-smoke

## The slim rig install: a wheel of this checkout, installed with [dock] (no torch, no bpy) into a
## fresh venv, runs colibri-dock sim-robot, sim, run and calibrate outside the checkout.
wheel-smoke: $(STAMP)
	.ci/wheel_smoke.sh $(PYTHON) $(BIN)/python

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
