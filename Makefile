# depfusion: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
DEMO   := out/demo

.PHONY: demo test install chromium clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job on the bundled templeRing subset (scenes/templeRing, 9 views).
demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/depfusion import middlebury scenes/templeRing/templeR_par.txt --images scenes/templeRing --out $(DEMO)/scene
	$(BIN)/depfusion match $(DEMO)/scene
	$(BIN)/depfusion validate $(DEMO)/scene
	$(BIN)/depfusion ingest $(DEMO)/scene --out $(DEMO)/templeRing.zarr
	$(BIN)/depfusion run $(DEMO)/templeRing.zarr --out $(DEMO)/fused.zarr --iterations 5
	$(BIN)/depfusion export $(DEMO)/fused.zarr --format ply -o $(DEMO)/templeRing.ply
	$(BIN)/depfusion export $(DEMO)/fused.zarr --format wrl -o $(DEMO)/templeRing.wrl
	$(BIN)/depfusion export $(DEMO)/fused.zarr --format glb --y-up -o $(DEMO)/templeRing.glb
	$(BIN)/depfusion report $(DEMO)/fused.zarr -o $(DEMO)/report

test: $(STAMP) chromium
	$(BIN)/python -m pytest -q

# Debian's headless Chromium for the report's 3D-view test (tests/test_report.py), if missing
chromium:
	@command -v chromium >/dev/null || { \
	    S=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	    $$S apt-get update -qq && \
	    $$S env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

clean:
	rm -rf $(VENV) out .pytest_cache
