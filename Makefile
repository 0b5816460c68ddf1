# Fresh-machine entry points (README): `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,intel]'
	touch $@

# The main job on the built-in data; the live page's URL is the first line printed
# (open it in a browser; it stays up 30 s after the session, Ctrl-C ends that early).
demo: setup
	$(BIN)/lscem acquire --out lscem-out --overwrite --serve 0 --serve-linger 30

test: setup
	$(BIN)/python -m pytest

bench: setup
	$(BIN)/lscem bench

clean:
	rm -rf $(VENV) lscem-out build *.egg-info
