PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow bench notebooks clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) (set PY=python3.x)"; exit 2; }
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/jaxleaf run configs/demo.toml --out runs/demo --overwrite

test: $(STAMP)
	$(BIN)/python -m pytest

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

# A Jupyter front end (JupyterLab) in the venv, then every notebook executed top to bottom
# (full size; executed copies in runs/notebooks/, the committed ones stay without outputs).
NB_STAMP := $(VENV)/.notebooks-installed
$(NB_STAMP): $(STAMP)
	$(BIN)/pip install -q -e ".[test,notebooks]"
	touch $(NB_STAMP)

notebooks: $(NB_STAMP)
	mkdir -p runs/notebooks
	$(BIN)/jupyter nbconvert --to notebook --execute --ExecutePreprocessor.timeout=3600 \
		--output-dir runs/notebooks notebooks/*.ipynb
	@echo "executed copies: runs/notebooks/; open the notebooks with: $(BIN)/jupyter lab notebooks/"

bench: $(STAMP)
	$(BIN)/python benchmarks/grow.py --cells 1024 --json

clean:
	rm -rf runs .pytest_cache
