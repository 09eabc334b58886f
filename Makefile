# lidarcal: `make demo` runs the whole chain on the simulated mission, `make test` the tests.
PY_SYSTEM ?= /usr/bin/python3
VENV      ?= .venv
PY        := $(VENV)/bin/python
DEBS      := python3-qgis qgis qgis-providers python3-pip python3-gdal gdal-bin python3-numpy python3-scipy \
             python3-pyproj proj-data python3-matplotlib python3-venv xvfb
STAMP     := $(VENV)/.lidarcal-setup

.PHONY: setup demo test test-fast bench plugin clean

setup: $(STAMP)
	@echo 'lidarcal is installed in $(VENV); put it on PATH with:  . $(VENV)/bin/activate'

$(STAMP): pyproject.toml Makefile
	@missing=$$(for p in $(DEBS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q 'install ok installed' || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@[ -x $(PY) ] || $(PY_SYSTEM) -m venv --system-site-packages $(VENV)
	$(PY) -m pip install -q --upgrade pip >/dev/null 2>&1 || true
	$(PY) -m pip install -q -e ".[test]"
	@$(PY) -c "import lidarcal, laspy, lazrs, numpy, scipy, pyproj; from osgeo import gdal; print('lidarcal', lidarcal.__version__, 'ready: laspy', laspy.__version__, 'GDAL', gdal.__version__)"
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/lidarcal demo --out demo-out --preset bcit

# Real PDAL 2.8.4 (docs/pdal.md): $LIDARCAL_SHARED/tools/pdal-env, else ../shared/tools/pdal-env;
# without it the [pdal] tests skip, saying why.
PDAL_ENV  := $(firstword $(wildcard $(LIDARCAL_SHARED)/tools/pdal-env) $(wildcard ../shared/tools/pdal-env))
WITH_PDAL := if [ -n "$(PDAL_ENV)" ] && pdal_env="$$(bash $(PDAL_ENV))" && [ -n "$$pdal_env" ]; then \
	  eval "$$pdal_env"; echo "real PDAL: $$(command -v pdal)"; \
	else echo "no real PDAL ($(or $(PDAL_ENV),no shared/tools/pdal-env)): the [pdal] tests skip"; fi

test: setup
	@$(WITH_PDAL); QT_QPA_PLATFORM=offscreen $(PY) -m pytest -q tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests (exit 5): failing"; fi; exit $$rc

test-fast: setup
	QT_QPA_PLATFORM=offscreen $(PY) -m pytest -q -m "not bcit" tests

bench: setup
	@$(WITH_PDAL); for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

plugin: setup
	$(PY) qgis_plugin/build_zip.py

clean:
	rm -rf demo-out dist build *.egg-info .pytest_cache
