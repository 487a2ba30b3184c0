# facepipe: `make` runs the whole pipeline on the bundled sample data, `make test` runs the tests.
# Both create .venv and install the pinned dependencies first when they are missing.

PYTHON ?= python3
JOBS ?= 2
VENV := .venv
BIN := $(VENV)/bin
INSTALLED := $(VENV)/.installed
FACEPIPE := $(BIN)/facepipe
RUN := $(FACEPIPE) run -j $(JOBS)

.PHONY: all pipeline test bench clean synth import fit cleanup register model report status info

all: pipeline

$(INSTALLED): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $@

pipeline: $(INSTALLED)
	$(RUN)

test: $(INSTALLED)
	$(BIN)/python -m pytest -q

synth: $(INSTALLED)
	$(RUN) synth_scans synth_gallery synth_images

import: $(INSTALLED)
	$(RUN) import_scans import_photos

fit: $(INSTALLED)
	$(RUN) fit fit_photos

cleanup: $(INSTALLED)
	$(RUN) cleanup

register: $(INSTALLED)
	$(RUN) register

model: $(INSTALLED)
	$(RUN) pdm model

report: $(INSTALLED)
	$(RUN) report

status: $(INSTALLED)
	$(FACEPIPE) status

info: $(INSTALLED)
	$(FACEPIPE) info

bench: $(INSTALLED)
	$(FACEPIPE) bench
	$(RUN) report   # the report shows the new benchmark tables and figures

clean:
	rm -rf build
