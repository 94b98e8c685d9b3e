# The two commands of the README. Each creates .venv on first use and installs what it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo lint test openni2-runtime bench scenarios check-config docs clean

$(STAMP): pyproject.toml
	@echo "installing companiond and its dependencies into $(VENV) (first use, or pyproject.toml changed)"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,bench,fast]'
	rm -f $(VENV)/.installed-*
	touch $@

demo: $(STAMP)
	$(BIN)/python -m sim.demo --config config.toml

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# Two workers, a whole file each: most of the suite waits on real-time emulators, and the tests of one file
# share their fixtures and ports.
test: $(STAMP) lint openni2-runtime
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

# The OpenNI2 tests (tests/test_xtion_openni2.py) run real OpenNI2 on Debian's libopenni2-0 and its Dummy device.
# Installed where make may (root, apt-get); otherwise, or if the install fails, those tests skip and say why.
openni2-runtime:
	@if ls /usr/lib/*/libOpenNI2.so.0 >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing Debian's libopenni2-0 for the OpenNI2 tests"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libopenni2-0) || \
			echo "could not install libopenni2-0: the OpenNI2 tests will skip"; \
	else \
		echo "libopenni2-0 is not installed (as root: apt-get install libopenni2-0): the OpenNI2 tests will skip"; \
	fi

bench: $(STAMP)
	$(BIN)/companiond bench

# The obstacle scenario suite (docs/scenarios.md): every scenarios/*.toml over 5 seeds, with and without its
# obstacles, about 4 min on 2 cores. The table goes to scenarios-report.md (for docs/occupancy.md); exit 1 on
# any collision or missed completion, so the report is written first and make then says the suite failed.
SCENARIO_SEEDS ?= 5
scenarios: $(STAMP)
	$(BIN)/python -m sim.scenarios run --seeds $(SCENARIO_SEEDS) --out scenarios-report.md

check-config: $(STAMP)
	$(BIN)/companiond check-config config.toml

docs: $(STAMP)
	$(BIN)/python -m companiond.config_docs > docs/config.md

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
