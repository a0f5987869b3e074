# Entry points on a fresh machine with only Python 3: `make run`, `make test` (the fast tests,
# for between edits) and `make check` (every test; what CI runs). Each creates the virtual
# environment when it is missing. torch comes first and pinned,
# so that the CPU wheel is used and nothing later resolves a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SUITE ?= sota

.PHONY: setup run test check lint perf clean

EXTRAS ?= dev
PIP := $(BIN)/pip install -q --disable-pip-version-check --no-compile

# pip compiles every installed file to bytecode in one process (over half of the install's
# time); compileall does the same on every core once everything is in (2 cores: 130 s -> 66 s
# in all). Its one failure is expected: torch ships a file of Python 3.12 syntax, which pip
# skips silently too.
$(BIN)/bench: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) torch==2.13.0
	$(PIP) -e '.[$(EXTRAS)]'
	$(BIN)/python -m compileall -q -j 0 "$$($(BIN)/python -c \
	    'import sysconfig; print(sysconfig.get_paths()["purelib"])')" > /dev/null || true
	touch $(BIN)/bench

setup: $(BIN)/bench

run: setup
	$(BIN)/bench run --suite $(SUITE)

# The tests marked slow (end-to-end runs, crashes, workers, PostgreSQL, studies) stay out.
test: setup
	MLFLOW_DISABLE_TELEMETRY=true $(BIN)/python -m pytest -m "not slow" -n 2 --dist loadfile

# --durations: CI's log names the slowest tests, so its time can be read, not guessed. Two
# xdist workers, a test file each at a time: the slow tests wait on processes they start (about
# 40 % of 2 cores busy when run one by one). Not more: 4 workers on this 2-core machine took
# 17 min 29 s of tests in a clean clone against 13 min 38 s with 2 (each slow test about twice as
# long; the waits are for CPU-bound processes, not for the clock). 3 workers, session 23, every
# extra installed: 948 s against 867 s with 2, back to back on one quiet machine.
check: setup
	MLFLOW_DISABLE_TELEMETRY=true $(BIN)/python -m pytest -n 2 --dist loadfile --durations=30

lint: setup
	$(BIN)/ruff check .

perf: setup
	$(BIN)/bench perf env

clean:
	rm -rf $(VENV) build *.egg-info
