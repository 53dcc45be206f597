# nova-uad: `make run` runs the main job on configs/sim.yaml, `make test` runs the tests.
# Both create .venv (Python 3.12) on first use and refresh it when pyproject.toml or
# requirements.lock change.

PYTHON ?= python3.12
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint lock clean proto

PLUGINS := plugins/lerobot_robot_dobot_nova2 plugins/lerobot_teleoperator_nova2_drag

$(STAMP): pyproject.toml requirements.lock $(addsuffix /pyproject.toml,$(PLUGINS))
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found: install Python 3.12 (pyenv: 'pyenv install 3.12'; the .python-version here then selects it) or run 'make PYTHON=/path/to/python3.12'"; exit 1; }
	@if [ -x $(BIN)/python ] && ! $(BIN)/python -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then echo "removing stale $(VENV) (not Python 3.12)"; rm -rf $(VENV); fi
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c requirements.lock -e '.[dev]' $(addprefix -e ,$(PLUGINS))
	@touch $(STAMP)

TINY := models/tiny-pi05

run: $(STAMP)
	$(BIN)/nova-uad config validate configs/sim.yaml
	@[ -f $(TINY)/model.safetensors ] || $(BIN)/nova-uad make-tiny-policy $(TINY)
	$(BIN)/nova-uad episode --config configs/sim.yaml --mock --mode uad --seconds 5

# The suite starts about 200 interpreters; with PYTHONDONTWRITEBYTECODE set (as on the CI machines) each would
# compile the project's modules again, so they are compiled once here (__pycache__ is git-ignored).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m compileall -q app drivers calibration plugins
	$(BIN)/python -m pytest -q

proto: $(STAMP)
	$(BIN)/python -m grpc_tools.protoc -I. --python_out=. --grpc_python_out=. app/remote/uad.proto

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The header's two comment lines are kept: they are read before the new file replaces the old one.
lock: $(STAMP)
	{ sed -n '1,2p' requirements.lock; $(BIN)/python -m pip freeze --exclude-editable | grep -v '^nova-uad'; } > requirements.lock.new
	@mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
