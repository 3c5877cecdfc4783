# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# the tests also train tiny detectors: they need the training extra (torch, from the local cache)
TEST_STAMP := $(VENV)/.installed-train

.PHONY: demo test lint install clean broker

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[dev,train]'
	touch $(STAMP) $(TEST_STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/companion demo

lint: $(TEST_STAMP)
	$(BIN)/ruff check companion tests bench
	$(BIN)/mypy companion

# The MQTT tests need a real mosquitto broker: installed from Debian when missing and root.
broker:
	@command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ] || \
	  { if [ "$$(id -u)" = 0 ]; then \
	      (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null) \
	      || echo "warning: could not install mosquitto; MQTT tests will be skipped"; \
	    else echo "note: mosquitto missing and not root; MQTT tests will be skipped"; fi; }

test: $(TEST_STAMP) broker
	$(BIN)/ruff check companion tests bench
	$(BIN)/mypy companion
	$(BIN)/python -m pytest --hypothesis-profile=ci

clean:
	rm -rf $(VENV) build *.egg-info
