# Both targets create (or reuse) .venv from the project's pinned requirements, then run.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv models clean

$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

demo: venv
	$(VENV)/bin/uavmon demo

test: venv
	$(PY) -m pytest -q

# Re-train the shipped models (seeded; see README "Models").
models: venv
	$(VENV)/bin/uavmon train states
	$(VENV)/bin/uavmon train predictors

clean:
	rm -rf $(VENV) build *.egg-info uavmon-demo.db*
