# Front door of the suite. `make install` builds .venv; every other target uses it.
PY ?= python3
VENV := .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install test test-portable test-all bench params clean replay

# Reproduction targets: table2 fig3 fig4 fig5 reproduce thresholds check-thresholds train-*.
include mk/reproduce.mk

install: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q -r requirements.txt
	touch $(STAMP)

# The tests of the kernel choice, the network and the policy again with the portable path forced
# (RTN_EXPLORER_PORTABLE=1): a CPU with AVX-512/AMX also exercises what an AVX2-only CPU runs.
PORTABLE_TESTS := tests/test_kernels.py tests/test_network.py tests/test_flatten.py tests/test_unpack.py \
	tests/test_fused_update.py tests/test_agent_policy.py tests/test_action_mask.py tests/test_centered.py

# `make test` runs two pytest processes side by side, one per core of the 2-core machines it runs on:
# shard A is TEST_SHARD_A (the files of the longest tests), shard B every other file (new files too)
# and then the portable-path run; shard A's output is printed after B's. TEST_JOBS=1: one process.
TEST_SHARD_A := tests/test_trainer.py tests/test_paper_figures.py
TEST_JOBS ?= 2
test: $(STAMP)
ifeq ($(TEST_JOBS),1)
	$(PYTHON) -m pytest -q --durations=15
	RTN_EXPLORER_PORTABLE=1 $(PYTHON) -m pytest -q $(PORTABLE_TESTS)
else
	@log=$$(mktemp); echo "shard A: $(PYTHON) -m pytest -q --durations=10 $(TEST_SHARD_A) (printed at the end)"; \
	$(PYTHON) -m pytest -q --durations=10 -p no:cacheprovider $(TEST_SHARD_A) > $$log 2>&1 & a=$$!; \
	echo "shard B: $(PYTHON) -m pytest -q --durations=10 $(addprefix --ignore=,$(TEST_SHARD_A))"; \
	$(PYTHON) -m pytest -q --durations=10 $(addprefix --ignore=,$(TEST_SHARD_A)) \
		&& echo "RTN_EXPLORER_PORTABLE=1 $(PYTHON) -m pytest -q $(PORTABLE_TESTS)" \
		&& RTN_EXPLORER_PORTABLE=1 $(PYTHON) -m pytest -q $(PORTABLE_TESTS); b=$$?; \
	wait $$a; ra=$$?; echo "==== shard A: $(TEST_SHARD_A)"; cat $$log; rm -f $$log; \
	echo "shard A exit $$ra, shard B and portable exit $$b"; test $$b -eq 0 && test $$ra -eq 0
endif

test-portable: $(STAMP)
	RTN_EXPLORER_PORTABLE=1 $(PYTHON) -m pytest -q $(PORTABLE_TESTS)

test-all: $(STAMP)
	$(PYTHON) -m pytest -q -m ""

bench: $(STAMP)
	$(PYTHON) -m benchmark bench --json

replay: $(STAMP)
	@f=$$(ls -t $$(find results runs -name '*.mcap' 2>/dev/null) 2>/dev/null | head -1); \
	if [ -z "$$f" ]; then echo "no recording found under results/ or runs/ (record one with make table2 RECORD=1)"; exit 1; fi; \
	echo "replaying $$f"; $(PYTHON) -m benchmark replay "$$f" --spawn

clean:
	rm -rf $(VENV) .pytest_cache
