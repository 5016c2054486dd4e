# Quick start: `make demo` (set up if needed, run both simulated systems) and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
SETUP_STAMP := $(VENV)/.cdrgp-installed

.PHONY: setup demo test test-fast model model-open clean

$(SETUP_STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: $(SETUP_STAMP)

demo: $(SETUP_STAMP)
	$(VENV)/bin/cell run --config configs/system1.yaml --sim --scenario 1 --seed 0 --out runs/demo-system1
	$(VENV)/bin/cell run --config configs/system2.yaml --sim --scenario 1 --seed 0 --out runs/demo-system2

test: $(SETUP_STAMP)
	$(PY) -m pytest -q

test-fast: $(SETUP_STAMP)
	$(PY) -m pytest -q -m "not integration"

# Regenerate the AiNSTEC boxes sets and retrain models/boxes/policy.pt (~35 min on 2 cores).
model: $(SETUP_STAMP)
	$(VENV)/bin/cell dataset generate --camera ainstec_pro_l_200 --scenes 400 --seed 0 --out data/boxes/train
	$(VENV)/bin/cell dataset generate --camera ainstec_pro_l_200 --scenes 40 --seed 100000 --out data/boxes/val
	$(VENV)/bin/cell train --config configs/perception/boxes.yaml
	cp runs/perception/boxes/model.pt models/boxes/policy.pt

# Generate the AiNSTEC open sets (scenarios 1-6 mixed, realism on, camera jitter) and train the
# class-agnostic models/open/policy.pt (~35 min alone on 2 cores, README; configs/perception/open.yaml).
model-open: $(SETUP_STAMP)
	$(VENV)/bin/cell dataset generate --camera ainstec_pro_l_200 --kind open --realism on --jitter --scenes 640 --seed 10000 --workers 2 --out data/open/train
	$(VENV)/bin/cell dataset generate --camera ainstec_pro_l_200 --kind open --realism on --jitter --scenes 40 --seed 110000 --workers 2 --out data/open/val
	mkdir -p runs/perception/open models/open
	$(VENV)/bin/cell train --config configs/perception/open.yaml > runs/perception/open/report.json
	cp runs/perception/open/model.pt models/open/policy.pt
	cp runs/perception/open/report.json models/open/train_report.json

clean:
	rm -rf runs .pytest_cache
