# fte_pipeline: one target per stage, plus demo / test / bench.
#   make demo   - create .venv, install, run the whole pipeline on the bundled real sample
#   make test   - install the test extras and run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
FTE    := $(BIN)/fte
RUN    ?= demo
ARGS   ?=
STAMP  := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)
FTE_RUN = $(FTE) $(1) --run $(RUN) $(ARGS)
# The bundled sample has 91 GT futures, under the stats stage's min_points: the demo exports with the released
# navtrain statistics (what released checkpoints were trained with). For a run of your own, STATS_ARGS= computes them.
STATS_ARGS ?= --source navtrain

.PHONY: install demo test bench clean ingest filter train-planner expand score select cot stats export report serve-scorer

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[vlm,hf,test,serve]'
	$(BIN)/python -m fte_pipeline.scoring.warmup
	rm -f $(VENV)/.installed-*; touch $@

install: $(STAMP)

ingest: $(STAMP)
	$(call FTE_RUN,ingest)
filter: $(STAMP)
	$(call FTE_RUN,filter)
train-planner: $(STAMP)
	$(call FTE_RUN,train-planner)
expand: $(STAMP)
	$(call FTE_RUN,expand)
score: $(STAMP)
	$(call FTE_RUN,score)
select: $(STAMP)
	$(call FTE_RUN,select)
cot: $(STAMP)
	$(call FTE_RUN,cot)
stats: $(STAMP)
	$(call FTE_RUN,stats) $(STATS_ARGS)
export: $(STAMP)
	$(call FTE_RUN,export)
report: $(STAMP)
	$(FTE) report --run $(RUN)
serve-scorer: $(STAMP)
	$(FTE) serve-scorer --run $(RUN) $(ARGS)

demo: ingest filter train-planner expand score select cot stats export report

test: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[ray]' 2>/dev/null || echo "ray extra unavailable: ray tests will be skipped"
	$(BIN)/python -m pytest -q tests $(ARGS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_ingest.py
	$(BIN)/python benchmarks/bench_scorer.py
	$(BIN)/python benchmarks/bench_planner.py
	$(BIN)/python benchmarks/bench_filter.py

clean:
	rm -rf runs/$(RUN)
