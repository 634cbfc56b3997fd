# The README's two commands (make demo, make test) set everything up on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_OUT := out/demo

.PHONY: demo test extension weights ranker ablations ablations-pretraining clean

$(STAMP): pyproject.toml constraints.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "Python 3.11 is needed (the bpy module exists only for it): make PYTHON=python3.11 ...")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The CPU build of torch first, so nothing pulls a CUDA build of several GB.
	$(BIN)/python -m pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[blender,dev,baselines,ray]'
	@# Open3D (the FPFH baseline) loads the system's libusb-1.0 on Linux; the rest works without it.
	@ldconfig -p 2>/dev/null | grep -q libusb-1.0 || ! command -v apt-get >/dev/null || \
		apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null 2>&1 && \
		apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || echo "note: libusb-1.0 is missing: the FPFH baseline cannot run"
	touch $(STAMP)

# Align the demo scan with every model of the demo's CAD library (36, of which 14 are in the
# room), then score the result with the official rules against the demo's annotation.
demo: $(STAMP)
	$(BIN)/scan2cad align --scan demo/scans/scene0000_00/scene0000_00_vh_clean_2.ply --cad-dir demo/shapenet \
		--out $(DEMO_OUT)/scene0000_00.json --csv $(DEMO_OUT)/predictions/scene0000_00.csv \
		--glb $(DEMO_OUT)/scene0000_00.glb --png $(DEMO_OUT)/scene0000_00.png
	$(BIN)/scan2cad evaluate --data demo --predictions $(DEMO_OUT)/predictions --json $(DEMO_OUT)/score.json

test: $(STAMP)
	$(BIN)/python -m pytest -q

# dist/scan2cad-<version>-<platform>.zip with the wheels of every dependency Blender lacks
# (torch, scipy, trimesh, embreex, cma; about 250 MB for linux-x64). Other platforms:
# make extension PLATFORMS="linux-x64 windows-x64 macos-arm64"
PLATFORMS ?= linux-x64
extension: $(STAMP)
	$(BIN)/scan2cad extension --out dist $(foreach p,$(PLATFORMS),--platform $(p))

# The shipped network weights (model/weights/), from nothing, in about 2 to 2.5 hours on 2
# cores (2 h 30 min in a rerun of 2026-12-20; its nine data commands took 39 minutes instead
# of 63 when run again on 2026-12-21 with faster fusion, CAD fields and sample shards, the same
# bits; the step timings below are older): a 60-scene synthetic dataset (CAD library seed 1, 48 models per family), its training
# and validation samples (21 minutes together on 2026-12-17, partly sharing the machine), a
# training run of 7000 steps with stretched CAD copies (0.60 s a step alone on the 2026-12-17
# host, about 70 minutes; the 2-core host's speed varies between days), then two more 60-scene
# datasets from other CAD libraries (seeds 11 and 13: 286 more training models) and their
# training samples (10 to 15 minutes each), and a second stage of 1000 steps on the training
# samples of all three libraries at once, from the first stage's weights at half the learning
# rate (0.73 s a step on a slow hour of the host, 22 minutes with loading the samples), then a
# 40-scene dataset of clean scans (seed 23: the scenes' own surfaces, no sensor) and its training
# samples (14 and 11 minutes on 2026-12-19, sharing the machine), then 120 clean floors each
# holding one model alone (seed 41, --kinds single) and their training samples (4 min 39 s and
# 2 min 40 s on 2026-12-21), and a third stage of 2000 steps on the training samples of all
# five, from the second stage's weights, with the CAD fields centred as the pipeline feeds them
# and the heatmap BCE weighing the target voxels above 0.12 (13 min 21 s with loading the
# samples on 2026-12-21, about 0.38 s a step), then a fourth stage of 1000 steps from the third's
# weights that trains the heatmap decoder alone with a soft Dice term added to its loss
# (--decoder-only --dice 1: 0.30 s a step alone on 2026-12-22, about 5.5 minutes with loading the
# samples); about 2 h 21 min in all by the sum of the steps measured on those hosts, not one run. The
# first two stages read the CAD models where their files leave them (--cad-frame file), as they
# were trained. See model/README.md for the figures of the shipped run.
WEIGHTS_WORK ?= build/weights
# The third and fourth stages' data and settings, but for their --init, --out and --steps.
LATE_STAGES = --data $(WEIGHTS_WORK)/train_samples $(WEIGHTS_WORK)/train_samples2 $(WEIGHTS_WORK)/train_samples3 \
	$(WEIGHTS_WORK)/train_samples_clean $(WEIGHTS_WORK)/train_samples_single --val $(WEIGHTS_WORK)/val_samples \
	--config small --lr 5e-4 --seed 2 --positives 10 --stretch 0.25 --validate-every 1000 --positive-level 0.12
# The third stage but for its --out and --steps (make ablations runs it too).
THIRD_STAGE = $(LATE_STAGES) --init $(WEIGHTS_WORK)/run2/weights.pt
weights: $(STAMP)
	$(BIN)/scan2cad synth --out $(WEIGHTS_WORK)/data --scenes 60 --seed 1 --models-per-family 48 --no-vox
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data --out $(WEIGHTS_WORK)/train_samples --split train
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data --out $(WEIGHTS_WORK)/val_samples --split val
	$(BIN)/scan2cad train --data $(WEIGHTS_WORK)/train_samples --val $(WEIGHTS_WORK)/val_samples \
		--out $(WEIGHTS_WORK)/run --config small --steps 7000 --positives 10 --stretch 0.25 --validate-every 1000 \
		--cad-frame file
	$(BIN)/scan2cad synth --out $(WEIGHTS_WORK)/data2 --scenes 60 --seed 11 --models-per-family 48 --no-vox
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data2 --out $(WEIGHTS_WORK)/train_samples2 --split train
	$(BIN)/scan2cad synth --out $(WEIGHTS_WORK)/data3 --scenes 60 --seed 13 --models-per-family 48 --no-vox
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data3 --out $(WEIGHTS_WORK)/train_samples3 --split train
	$(BIN)/scan2cad train --data $(WEIGHTS_WORK)/train_samples $(WEIGHTS_WORK)/train_samples2 $(WEIGHTS_WORK)/train_samples3 \
		--val $(WEIGHTS_WORK)/val_samples \
		--out $(WEIGHTS_WORK)/run2 --config small --steps 1000 --lr 5e-4 --seed 1 --positives 10 --stretch 0.25 \
		--validate-every 1000 --init $(WEIGHTS_WORK)/run/weights.pt --cad-frame file
	$(BIN)/scan2cad synth --out $(WEIGHTS_WORK)/data_clean --scenes 40 --seed 23 --models-per-family 48 --no-vox \
		--scan-style clean
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data_clean --out $(WEIGHTS_WORK)/train_samples_clean --split train
	$(BIN)/scan2cad synth --out $(WEIGHTS_WORK)/data_single --scenes 120 --seed 41 --models-per-family 48 --no-vox \
		--scan-style clean --kinds single
	$(BIN)/scan2cad samples --data $(WEIGHTS_WORK)/data_single --out $(WEIGHTS_WORK)/train_samples_single --split train
	$(BIN)/scan2cad train $(THIRD_STAGE) --out $(WEIGHTS_WORK)/run4 --steps 2000
	$(BIN)/scan2cad train $(LATE_STAGES) --init $(WEIGHTS_WORK)/run4/weights.pt --out $(WEIGHTS_WORK)/run5 \
		--steps 1000 --dice 1 --decoder-only
	mkdir -p model/weights && cp $(WEIGHTS_WORK)/run5/weights.pt model/weights/scan2cad_small.pt
	cp $(WEIGHTS_WORK)/run/curves.png model/weights/training_curves.png
	cp $(WEIGHTS_WORK)/run2/curves.png model/weights/training_curves_stage2.png
	cp $(WEIGHTS_WORK)/run4/curves.png model/weights/training_curves_stage3.png
	cp $(WEIGHTS_WORK)/run5/curves.png model/weights/training_curves_stage4.png

# The paper's Table 1 ablations on our data, after make weights (its samples and second stage):
# the third stage as shipped but 1000 steps long, then without symmetric targets, without the
# scale loss, without the compatibility loss (every pair scored) and without all three, each
# evaluated on the validation samples ($(ABLATION_WORK)/NAME.json). 64 minutes for the five on
# 2 cores; the figures of 2026-12-21 are in model/README.md ("Ablations").
ABLATION_WORK ?= build/ablations
define evaluate_ablation
	$(BIN)/scan2cad eval-correspondences --samples $(WEIGHTS_WORK)/val_samples \
		--weights $(ABLATION_WORK)/$(1)/weights.pt --json $(ABLATION_WORK)/$(1).json
endef
define ablation
	$(BIN)/scan2cad train $(THIRD_STAGE) --out $(ABLATION_WORK)/$(1) --steps 1000 $(2)
	$(call evaluate_ablation,$(1))
endef
ablations: $(STAMP)
	$(call ablation,full,)
	$(call ablation,no_symmetry,--no-symmetry)
	$(call ablation,no_scale,--no-scale)
	$(call ablation,no_compatibility,--no-compat)
	$(call ablation,none,--no-symmetry --no-scale --no-compat)

# The paper's pre-training rows of Table 1, which act at the start of training, so each is a
# first stage from nothing: the first library's samples (make weights' first three commands),
# 3000 steps of its first stage's recipe, with the CAD encoder pre-trained for 300 steps (the
# recipe's), not pre-trained, and pre-trained with its first 1 or all 3 blocks then fixed.
# About 75 minutes for the four on 2 cores; the figures of 2026-12-24 are in model/README.md.
PRETRAINING_STAGE = --data $(WEIGHTS_WORK)/train_samples --val $(WEIGHTS_WORK)/val_samples --config small \
	--steps 3000 --positives 10 --stretch 0.25 --validate-every 1000
define pretraining_ablation
	$(BIN)/scan2cad train $(PRETRAINING_STAGE) --out $(ABLATION_WORK)/$(1) $(2)
	$(call evaluate_ablation,$(1))
endef
ablations-pretraining: $(STAMP)
	$(call pretraining_ablation,pt_none_fixed,)
	$(call pretraining_ablation,no_pt,--pretrain-steps 0)
	$(call pretraining_ablation,pt_1_fixed,--freeze-pretrained 1)
	$(call pretraining_ablation,pt_3_fixed,--freeze-pretrained 3)

# Pruning's learned candidate ranker (core/candidate_ranker.json), from the network's third stage
# in about 25 to 30 minutes on 2 cores: two sets of 24 synthetic rooms (CAD libraries seed 19 and
# 7, no model in common with the network's training), a bench run on each that writes every
# candidate pruning ranked (its rank without a ranker), and the fit of the trees to them
# (seconds). The third stage, not the shipped fourth: trees fit to the fourth stage's candidates
# placed fewer objects with it than these (347 against 355 in three room sets; model/README.md).
# The shipped trees came from the third stage's shipped bytes:
# git show 1e500b4:model/weights/scan2cad_small.pt > FILE, then make ranker RANKER_WEIGHTS=FILE.
RANKER_WORK ?= build/ranker
RANKER_WEIGHTS ?= $(WEIGHTS_WORK)/run4/weights.pt
ranker: $(STAMP)
	$(BIN)/scan2cad synth --out $(RANKER_WORK)/rooms19 --scenes 24 --seed 19 --no-vox
	$(BIN)/scan2cad synth --out $(RANKER_WORK)/rooms7 --scenes 24 --seed 7 --no-vox
	$(BIN)/scan2cad bench --data $(RANKER_WORK)/rooms19 --out $(RANKER_WORK)/bench19 \
		--candidates $(RANKER_WORK)/candidates19 --prune ranker= --weights $(RANKER_WEIGHTS)
	$(BIN)/scan2cad bench --data $(RANKER_WORK)/rooms7 --out $(RANKER_WORK)/bench7 \
		--candidates $(RANKER_WORK)/candidates7 --prune ranker= --weights $(RANKER_WEIGHTS)
	$(BIN)/scan2cad train-ranker --set $(RANKER_WORK)/rooms19 $(RANKER_WORK)/candidates19 \
		--set $(RANKER_WORK)/rooms7 $(RANKER_WORK)/candidates7 --out core/candidate_ranker.json

clean:
	rm -rf out dist build .pytest_cache
