# The two set-up commands: `make demo` and `make test`. Each creates .venv when missing and installs
# what it needs (system packages included, see tools/scripts/system-deps.sh).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.dnctl-installed
DEMO_OUT ?= demo-out

.PHONY: demo test bench eval install clean

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml constraints.txt
	./tools/scripts/system-deps.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,realsense,dynamixel]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider tests

demo: $(STAMP)
	$(VENV)/bin/dnctl demo --out $(DEMO_OUT)

bench: $(STAMP)
	$(PY) -m bench

# The evaluation of docs/method.md from nothing (record, train without a time budget, dnctl eval): ~1 h.
EVAL_OUT ?= eval-out
eval: $(STAMP)
	$(PY) -m bench.paper_eval --out $(EVAL_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) $(EVAL_OUT) build *.egg-info
