# The two commands of the README:  `make demo`  and  `make test`.
# Both create .venv and install the project with every extra on first use (fresh machine included).
PY      ?= python3
VENV    := .venv
STAMP   := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[all]'
	$(VENV)/bin/python -m himo_lib.estimators._kernels  # compile the numba kernels once (disk cache)
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/himo demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) out .pytest_cache
