# Reproduction of the paper's Table 2 and Fig. 3-5 (docs/spec.md §11): paper_figures/ + results/experiments.json.
# Included from the top Makefile, which defines PYTHON and STAMP (not redefined here).
#
#   make table2 | fig3 | fig4 | fig5   stage 1 (evaluate every entry from its committed checkpoint, UAVs 2..6)
#                                      then stage 2 (summary.csv, <exp>.md, paper_figures/<exp>.png/.pdf);
#                                      entries without a checkpoint are skipped and shown as "not trained yet"
#   make fig3-5                        the three figures; make reproduce: all four
#   make fig3_tight | fig4_tight       ours: Fig. 3 / Fig. 4's entries and claims in the tight world (energy 150-200)
#       EPISODES=100 (default; EPISODES=5000 is the paper's protocol)  SEED=0  RECORD=1 (MCAP recordings)
#       REUSE=1 (stage 2 only, from the saved per-episode tables: keep every entry whose evaluation is on disk)
#       THREADS=1 (torch threads of the RTN per worker)  JOBS=2 (worker processes: entries x UAV counts in
#       parallel; JOBS=1 evaluates one after another, with the progress bar)
#   make train-table2 | train-fig4 | train-fig5
#                                      train every agent of the experiment that has no checkpoint yet
#                                      (PRESET=cpu) into runs/<experiment>/<entry>, then export the inference
#                                      checkpoint + run record to results/checkpoints/<experiment>/<entry>/
#   make fig-energy                    the energy-budget sweep (results/energy/sweep.json): every entry at initial
#                                      energies [b, b+50], b = 100..400, 2 and 4 UAVs, 50 episodes of seed
#                                      0 (the test stream) -> results/energy/energy_sweep.csv, then paper_figures/fig_energy.png/.pdf
#                                      from that CSV alone; ENERGY_EPISODES=N, REUSE=1, JOBS, THREADS as above
#   make train-fig4-anneal | train-fig5-anneal | train-table2-anneal
#                                      continue each published agent of the experiment (Table 2: none, global_local,
#                                      no_action_mask; centering's budget is matched by wall-clock) with cpu_anneal's
#                                      last 20,000 gradient steps into runs/cpu_anneal/<experiment>/<entry>, then
#                                      publish it to results/checkpoints/cpu_anneal/<experiment>/<entry>/
#   make train-fig-energy              train RTN-Explorer at the tight budget (world tight, energy 150-200), PRESET=cpu
#   make train-fig-energy-anneal       the sweep's tight agent: that run continued with cpu_anneal's last 20,000
#                                      gradient steps -> results/checkpoints/cpu_anneal/energy/tight/
#   make train-fig-energy-constant     cpu_anneal from scratch in the tight world with the constant penalty
#                                      -> results/checkpoints/cpu_anneal/energy/tight_constant/
#   make leaderboard                   README.md's leaderboard: evaluate every missing cell of results/leaderboard/rows.json
#                                      (100 episodes of seed 0 at 2-6 UAVs, paper and tight worlds) into
#                                      results/leaderboard/<world>/<row>.csv, then rewrite the README's table from
#                                      results/ (stage 2: python -m paper_figures leaderboard); JOBS, THREADS as above
#   make headline                      RTN-Explorer with the HEADLINE_PRESET=cpu_anneal recipe, HEADLINE_SEEDS=0 1 2
#                                      through the sweep (each continues the Table 2 agent), HEADLINE_EPISODES=200
#                                      test episodes per UAV count, greedy and Eq. 28 -> results/<preset>/ and the
#                                      README's headline; for the registered preset (cpu_anneal) also the
#                                      registry's `headline` experiment (results/headline/: the sweep's
#                                      evaluations as stage-1 tables, the baselines beside them), which the
#                                      CI thresholds guard
#   make headline HEADLINE_FROM=scratch  the same with every seed trained from the first gradient step
#                                      (HEADLINE_SEEDS=1 2 3, independent trainings) -> results/<preset>_scratch/,
#                                      results/checkpoints/<preset>_scratch/s<seed>/ and the registry's
#                                      `headline_scratch` experiment
#   make headline HEADLINE_PRESET=cpu_al HEADLINE_FROM=scratch  the cpu_al recipe from scratch (seeds 1 2 3)
#                                      -> results/cpu_al_scratch/ and the registry's `headline_cpu_al` experiment
#   make thresholds                    results/thresholds.csv from the full evaluation (N_CI=10 episodes)
#   make check-thresholds              CI: shipped checkpoints + frontier on N_CI seeded episodes (JOBS worker
#                                      processes); fails on a shortfall

EPISODES ?= 100
SEED ?= 0
RECORD ?=
PRESET ?= cpu
N_CI ?= 10
THREADS ?= 1
JOBS ?= 2
RESULTS ?= results
RUNS ?= runs
PF = $(PYTHON) -m paper_figures
# README.md's generated regions (Table 2, the leaderboard) follow the repository's own results/ only
PF_README = $(if $(filter results,$(RESULTS)),$(PF) readme --results $(RESULTS),@echo "README.md not rewritten (RESULTS=$(RESULTS))")

# ---- trainer wiring -----------------------------------------------------------------------------
# `$(call PF_PUBLISH,RUN_DIR,OUT_DIR,DTYPE)` writes OUT_DIR/agent.pt (the inference export of the run's
# newest checkpoint, what `--policy rtn --checkpoint` loads) and its run record beside it: run.json (the
# run's config.json: preset, budget), metrics.csv, eval.csv, command.txt, git.json, checkpoints_at_stop.txt
# and learning_curve.png (agents.checkpoint publish_run).
PF_PUBLISH = $(PYTHON) -m agents.checkpoint publish $(1) $(2) --dtype $(3)

# $(call pf_agent,EXPERIMENT,ENTRY,VARIANT,PENALTY,D_M D_T,DTYPE[,EXTRA TRAIN FLAGS[,PRESET]]): the rule that
# makes one checkpoint (PRESET: default $(PRESET)). Order-only on $(STAMP): reinstalling the venv never retrains.
# A killed run is resumed, a finished one only published (--resume-if-started: agents.run.train_cell, the
# sweep's way too).
define pf_agent
$(RESULTS)/checkpoints/$(1)/$(2)/agent.pt: | $(STAMP)
	$(PYTHON) -m benchmark train --preset $(or $(8),$(PRESET)) --variant $(3) --penalty $(4) --difficulty $(5) \
		--out $(RUNS)/$(1)/$(2) --resume-if-started $(7)
	$$(call PF_PUBLISH,$(RUNS)/$(1)/$(2),$$(@D),$(6))
endef

# The agents (results/experiments.json "train"; tests/test_paper_figures.py checks the two agree).
PF_TABLE2_AGENTS := none global_local centering global_local+centering
PF_FIG4_AGENTS := constant euclidean manhattan
PF_FIG5_AGENTS := d1_2 d2_1 d2_2
PF_RTN := $(RESULTS)/checkpoints/table2/global_local+centering/agent.pt

$(foreach v,$(filter-out centering none,$(PF_TABLE2_AGENTS)),$(eval $(call pf_agent,table2,$(v),$(v),shortest_path,1 1,fp32)))
# The unprocessed network's 2.5 M weights are published in bf16 too (5 MB; it acts in bf16 autocast either way).
$(eval $(call pf_agent,table2,none,none,shortest_path,1 1,bf16))
# Centering alone costs ~8.5x more per step (bench): its budget is matched by wall-clock (results/experiments.json
# "note"); its 12.5 M weights are published in bf16 (25 MB; the network acts in bf16 autocast either way).
$(eval $(call pf_agent,table2,centering,centering,shortest_path,1 1,bf16,--set total_gradient_steps=20000 --set checkpoint_interval=2000))
# Ours, beside Table 2: RTN-Explorer choosing among all six actions (the safety controller handles "land").
$(eval $(call pf_agent,table2,no_action_mask,global_local+centering,shortest_path,1 1,fp32,--set action_mask=false))
$(foreach p,$(PF_FIG4_AGENTS),$(eval $(call pf_agent,fig4,$(p),global_local+centering,$(p),1 1,fp32)))
$(foreach d,$(PF_FIG5_AGENTS),$(eval $(call pf_agent,fig5,$(d),global_local+centering,shortest_path,$(subst _, ,$(patsubst d%,%,$(d))),fp32)))

# $(call pf_continue,EXPERIMENT,ENTRY,PRESET): the published agent of EXPERIMENT/ENTRY continued with PRESET's
# recipe (cpu_anneal: its last 20,000 gradient steps, as the headline's seeds continue the Table 2 agent) into
# $(RUNS)/PRESET/EXPERIMENT/ENTRY, published to results/checkpoints/PRESET/EXPERIMENT/ENTRY/ in fp32.
define pf_continue
$(RESULTS)/checkpoints/$(3)/$(1)/$(2)/agent.pt: | $(STAMP) $(RESULTS)/checkpoints/$(1)/$(2)/agent.pt
	$(PYTHON) -m benchmark train --preset $(3) --continue-from $(RESULTS)/checkpoints/$(1)/$(2) --threads $(THREADS) \
		--out $(RUNS)/$(3)/$(1)/$(2) --resume-if-started
	$$(call PF_PUBLISH,$(RUNS)/$(3)/$(1)/$(2),$$(@D),fp32)
endef
ANNEAL := cpu_anneal
$(foreach p,$(PF_FIG4_AGENTS),$(eval $(call pf_continue,fig4,$(p),$(ANNEAL))))
$(foreach d,$(PF_FIG5_AGENTS),$(eval $(call pf_continue,fig5,$(d),$(ANNEAL))))
$(foreach v,none global_local no_action_mask,$(eval $(call pf_continue,table2,$(v),$(ANNEAL))))
train-fig4-anneal: $(foreach p,$(PF_FIG4_AGENTS),$(RESULTS)/checkpoints/$(ANNEAL)/fig4/$(p)/agent.pt)
train-fig5-anneal: $(foreach d,$(PF_FIG5_AGENTS),$(RESULTS)/checkpoints/$(ANNEAL)/fig5/$(d)/agent.pt)
train-table2-anneal: $(foreach v,none global_local no_action_mask,$(RESULTS)/checkpoints/$(ANNEAL)/table2/$(v)/agent.pt)

# The energy-budget sweep's agent trained where the budget binds (results/energy/sweep.json, entry rtn_tight).
$(eval $(call pf_agent,energy,tight,global_local+centering,shortest_path,1 1,fp32,--world tight))
$(eval $(call pf_continue,energy,tight,$(ANNEAL)))
train-fig-energy-anneal: $(RESULTS)/checkpoints/$(ANNEAL)/energy/tight/agent.pt
# The constant penalty where the budget binds: cpu_anneal from scratch in the tight world (results/energy/README.md).
$(eval $(call pf_agent,$(ANNEAL)/energy,tight_constant,global_local+centering,constant,1 1,fp32,--world tight --seed 0,$(ANNEAL)))
train-fig-energy-constant: $(RESULTS)/checkpoints/$(ANNEAL)/energy/tight_constant/agent.pt

.PHONY: table2 fig3 fig4 fig5 fig3_tight fig4_tight fig3-5 reproduce headline results-index thresholds check-thresholds train-table2 train-fig4 train-fig5 \
	fig-energy train-fig-energy train-fig-energy-anneal train-fig-energy-constant leaderboard train-fig4-anneal train-fig5-anneal train-table2-anneal

train-table2: $(STAMP) $(foreach v,$(PF_TABLE2_AGENTS) no_action_mask,$(RESULTS)/checkpoints/table2/$(v)/agent.pt)
train-fig4: $(STAMP) $(PF_RTN) $(foreach p,$(PF_FIG4_AGENTS),$(RESULTS)/checkpoints/fig4/$(p)/agent.pt)
train-fig5: $(STAMP) $(PF_RTN) $(foreach d,$(PF_FIG5_AGENTS),$(RESULTS)/checkpoints/fig5/$(d)/agent.pt)
train-fig-energy: $(STAMP) $(PF_RTN) $(RESULTS)/checkpoints/energy/tight/agent.pt

# ---- stage 1 + stage 2 ----------------------------------------------------------------------------
PF_RECORD_FLAG = $(if $(filter 1 yes true,$(RECORD)),--record)

PF_REUSE_FLAG = $(if $(filter 1 yes true,$(REUSE)),--reuse)
PF_EVALUATE = $(PF) evaluate --episodes $(EPISODES) --seed $(SEED) --threads $(THREADS) --jobs $(JOBS) \
	--results $(RESULTS) --progress $(PF_RECORD_FLAG) $(PF_REUSE_FLAG)

table2 fig3 fig4 fig5 fig3_tight fig4_tight: $(STAMP)
	$(PF_EVALUATE) $@
	$(PF) report $@ --results $(RESULTS)
	$(PF_README)

# One process for several experiments: an evaluation they share (e.g. RTN-Explorer at [1,1]) runs once.
fig3-5: $(STAMP)
	$(PF_EVALUATE) fig3 fig4 fig5
	$(PF) report fig3 fig4 fig5 --results $(RESULTS)

reproduce: $(STAMP)
	$(PF_EVALUATE) table2 fig3 fig4 fig5
	$(PF) report table2 fig3 fig4 fig5 --results $(RESULTS)
	$(PF_README)

# ---- the energy-budget sweep: stage 1 (results/energy/) then stage 2 (the figure, from energy_sweep.csv alone) ----
ENERGY_EPISODES ?=
fig-energy: $(STAMP)
	$(PF) energy-sweep $(if $(ENERGY_EPISODES),--episodes $(ENERGY_EPISODES)) --threads $(THREADS) --jobs $(JOBS) \
		--results $(RESULTS) --progress $(PF_REUSE_FLAG)
	$(PF) fig-energy --results $(RESULTS)

# ---- the headline: RTN-Explorer with the HEADLINE_PRESET recipe (default cpu_anneal), one sweep cell per
# training seed, each a continuation of the Table 2 agent (its last 20,000 gradient steps), evaluated on
# HEADLINE_EPISODES test episodes per UAV count under greedy and Eq. 28; the sweep's tables, each seed's
# agent and its greedy failure analysis go to results/<preset>/ and results/checkpoints/<preset>/s<seed>/ --
HEADLINE_REGISTERED := cpu_anneal
HEADLINE_PRESET ?= $(HEADLINE_REGISTERED)
HEADLINE_FROM ?= continued
ifeq ($(filter continued scratch,$(HEADLINE_FROM)),)
$(error HEADLINE_FROM=$(HEADLINE_FROM) is not valid; allowed values: continued, scratch)
endif
HEADLINE_SCRATCH = $(filter scratch,$(HEADLINE_FROM))
HEADLINE_SEEDS ?= $(if $(HEADLINE_SCRATCH),1 2 3,0 1 2)
HEADLINE_EPISODES ?= 200
HEADLINE_SWEEP = $(RUNS)/sweep_$(HEADLINE_PRESET)_$(HEADLINE_FROM)
HEADLINE_CELL = global_local+centering__shortest_path__d1-1__s
# where the tables and agents go, and the registry's experiment that reports them (where it has one)
HEADLINE_NAME = $(HEADLINE_PRESET)$(if $(HEADLINE_SCRATCH),_scratch)
HEADLINE_EXPERIMENT = $(if $(filter $(HEADLINE_REGISTERED),$(HEADLINE_PRESET)),headline$(if $(HEADLINE_SCRATCH),_scratch),headline_$(HEADLINE_PRESET))
HEADLINE_EXPERIMENTS := headline headline_scratch headline_cpu_al
headline: $(STAMP)
	$(PYTHON) -m benchmark sweep --preset $(HEADLINE_PRESET) \
		$(if $(HEADLINE_SCRATCH),,--continue-from $(RESULTS)/checkpoints/table2/global_local+centering) \
		--variants global_local+centering --penalties shortest_path --difficulties 1,1 --seeds $(HEADLINE_SEEDS) \
		--episodes $(HEADLINE_EPISODES) --eval-seed $(SEED) --workers $(JOBS) --out $(HEADLINE_SWEEP)
	mkdir -p $(RESULTS)/$(HEADLINE_NAME)
	cd $(HEADLINE_SWEEP) && cp sweep.json summary.csv summary.md per_seed.csv episodes.csv \
		$(abspath $(RESULTS))/$(HEADLINE_NAME)/
	set -e; for s in $(HEADLINE_SEEDS); do \
		$(call PF_PUBLISH,$(HEADLINE_SWEEP)/runs/$(HEADLINE_CELL)$$s,$(RESULTS)/checkpoints/$(HEADLINE_NAME)/s$$s,fp32); done
	for s in $(HEADLINE_SEEDS); do echo $$s; done | OMP_NUM_THREADS=$(THREADS) xargs -P $(JOBS) -I{} \
		$(PYTHON) -m benchmark diagnose failures --checkpoint $(RESULTS)/checkpoints/$(HEADLINE_NAME)/s{}/agent.pt \
			--action-selections greedy --uavs 2 3 4 5 6 --episodes $(HEADLINE_EPISODES) --seed $(SEED) \
			--threads $(THREADS) --out $(RESULTS)/$(HEADLINE_NAME)/failures/s{} --force
	$(if $(filter $(HEADLINE_EXPERIMENTS),$(HEADLINE_EXPERIMENT)),$(PF) evaluate $(HEADLINE_EXPERIMENT) \
		--episodes $(HEADLINE_EPISODES) --seed $(SEED) --threads $(THREADS) --jobs $(JOBS) --results $(RESULTS) \
		--progress $(PF_REUSE_FLAG) && $(PF) report $(HEADLINE_EXPERIMENT) --results $(RESULTS))
	$(PF_README)

# ---- results/README.md: the published agents and bench files, generated from results/ -----------------
results-index: $(STAMP)
	$(PF) results-index --results $(RESULTS)

# ---- the README's leaderboard: stage 1 runs the evaluate command of every missing cell (JOBS at a time; a
# command that fails stops the target), stage 2 rewrites the table between the README's leaderboard markers ----
leaderboard: $(STAMP)
	@set -e; cmds=$$($(PF) leaderboard --commands --results $(RESULTS) --python $(PYTHON)); \
	echo "leaderboard: $$(printf '%s' "$$cmds" | grep -c . || true) evaluation(s) to run"; \
	printf '%s\n' "$$cmds" | grep . | OMP_NUM_THREADS=$(THREADS) xargs -r -P $(JOBS) -I{} sh -c 'echo "{}"; {} --no-progress'
	$(PF) leaderboard --results $(RESULTS)

# ---- CI thresholds ---------------------------------------------------------------------------------
thresholds: $(STAMP)
	$(PF) thresholds derive --episodes $(N_CI) --results $(RESULTS)

check-thresholds: $(STAMP)
	$(PF) thresholds check --threads $(THREADS) --jobs $(JOBS) --results $(RESULTS)
