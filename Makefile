PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-test
RUN_STAMP := $(VENV)/.installed

.PHONY: run test lint bench evaluate clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# setup.py compiles the edge search's C extension in place: a changed source rebuilds it.
BUILD_INPUTS := pyproject.toml setup.py $(wildcard efrs_service/perception/*.c efrs_service/perception/*.h)

$(RUN_STAMP): $(BUILD_INPUTS) | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

$(STAMP): $(BUILD_INPUTS) | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@ $(RUN_STAMP)

## Serves the live service on the bundled recording, looping: no hardware needed. Open the URL it prints.
run: $(RUN_STAMP)
	$(BIN)/efrs serve

## Installs the test extras (and, as root, Debian's chromium for the status page's browser test) and
## runs lint plus the whole test suite. Playwright drives that chromium: its own browser download needs
## a network this machine does not have.
test: $(STAMP)
	@if [ ! -x /usr/bin/chromium ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian's chromium for the status page's browser test (log: /tmp/efrs-chromium-install.log)"; \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } \
	      >/tmp/efrs-chromium-install.log 2>&1 \
	      || { tail -n 5 /tmp/efrs-chromium-install.log; echo "chromium install FAILED: the browser test will skip"; }; \
	  else \
	    echo "no /usr/bin/chromium and not root: the status page's browser test will skip"; \
	  fi; \
	fi
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(RUN_STAMP)
	$(BIN)/efrs bench

clean:
	rm -rf $(VENV) build *.egg-info
