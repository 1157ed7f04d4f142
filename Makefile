# The two entry points of the README: `make demo` and `make test`. Each creates the virtual
# environment on first use and installs what it needs.
VENV   ?= .venv
PYTHON ?= python3
PY     := $(VENV)/bin/python
# The CPU build of torch goes in first: stable-baselines3 needs torch, and a plain `torch`
# requirement would otherwise pull a multi-GB CUDA build.
TORCH_CPU ?= torch==2.13.0

.PHONY: demo test bench docs serve-docs clean

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q $(TORCH_CPU)
	$(PY) -m pip install -q -e ".[test,manipulation,ray,docs]"
	touch $@

demo: $(VENV)/.installed
	$(PY) examples/demo.py

test: $(VENV)/.installed
	$(PY) -m pytest -q

# The site into site/; --strict: a warning (broken link, missing include, docstring problem) fails.
docs: $(VENV)/.installed
	$(VENV)/bin/mkdocs build --strict

serve-docs: $(VENV)/.installed
	$(VENV)/bin/mkdocs serve --strict

bench: $(VENV)/.installed
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build site *.egg-info
