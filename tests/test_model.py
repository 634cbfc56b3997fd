"""The correspondence network: shapes, losses, metrics, training and resuming, weights, inference."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from scan2cad.model import weights as weights_io
from scan2cad.model.inference import Predictor, otsu_threshold
from scan2cad.model.losses import LossSwitches, correspondence_loss
from scan2cad.model.metrics import CorrespondenceMetrics
from scan2cad.model.network import CONFIGS, CorrespondenceNet, heatmap_from_logits, inference_copy, multiply_adds
from scan2cad.model.samples import SampleStore, draw_stretch, stretch_cad
from scan2cad.model.train import TrainSettings, _balanced_plan, _batches, train


@pytest.mark.parametrize("name", ["small", "paper"])
def test_network_shapes_and_published_feature_sizes(name):
    net = CorrespondenceNet(CONFIGS[name]).eval()
    scan, cad = torch.zeros(2, 64, 64, 64), torch.zeros(2, 32, 32, 32)
    assert net.encode_scan(scan).shape == (2, 64, 4, 4, 4)
    assert net.encode_cad(cad).shape == (2, 8, 4, 4, 4)
    out = net(scan, cad)
    assert out["heatmap_logits"].shape == (2, 32, 32, 32) and out["compat_logit"].shape == (2,)
    assert out["scale"].shape == (2, 3)
    heat = heatmap_from_logits(out["heatmap_logits"])
    assert torch.all(heat >= 0) and torch.all(heat.flatten(1).sum(1) <= 1.0 + 1e-5)


def test_small_is_cheaper_than_paper():
    small, paper = multiply_adds(CONFIGS["small"]), multiply_adds(CONFIGS["paper"])
    assert sum(small.values()) * 4 < sum(paper.values())


def test_the_inference_copy_computes_what_the_network_computes_and_leaves_it_alone():
    torch.manual_seed(1)
    net = CorrespondenceNet(CONFIGS["small"]).eval()
    norms = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm3d)]
    for m in norms:  # trained-looking statistics, so that a wrong fold shows
        m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.2, 3.0)
        m.weight.data.uniform_(0.5, 1.5), m.bias.data.uniform_(-0.3, 0.3)
    fast = inference_copy(net)
    assert not any(isinstance(m, torch.nn.BatchNorm3d) for m in fast.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm3d) for m in net.modules()) == len(norms)
    scan, cad = torch.randn(3, 64, 64, 64) * 0.1, torch.rand(3, 32, 32, 32) * 5
    with torch.no_grad():
        want, got = net(scan, cad), fast(scan, cad)
    for key in ("compat_logit", "scale", "heatmap_logits"):
        assert torch.allclose(want[key], got[key], atol=1e-4, rtol=1e-4), key


def _batch(n=4, positives=2):
    torch.manual_seed(0)
    heat = torch.zeros(n, 32, 32, 32)
    heat[:positives, 10, 12, 14] = 1.0
    label = torch.tensor([1.0] * positives + [0.0] * (n - positives))
    return torch.randn(n, 64, 64, 64) * 0.05, torch.rand(n, 32, 32, 32) * 4, heat, torch.ones(n, 3) * 1.2, label


def test_decoding_only_the_positives_gives_their_heatmaps_and_the_same_loss():
    net = CorrespondenceNet(CONFIGS["small"]).eval()  # eval: batch norm must not see the batch
    scan, cad, heat, scale, label = _batch()
    with torch.no_grad():
        full = net(scan, cad)
        part = net(scan, cad, decode=label > 0.5)
        none = net(scan, cad, decode=torch.zeros(4, dtype=torch.bool))
    assert part["heatmap_logits"].shape == (2, 32, 32, 32) and none["heatmap_logits"].shape == (0, 32, 32, 32)
    assert torch.allclose(part["heatmap_logits"], full["heatmap_logits"][:2], atol=1e-5)
    assert torch.equal(part["compat_logit"], full["compat_logit"])
    a, b = correspondence_loss(full, heat, scale, label), correspondence_loss(part, heat, scale, label)
    assert torch.isclose(a["total"], b["total"], rtol=1e-5)
    with pytest.raises(ValueError, match="other samples"):
        correspondence_loss(part, heat, scale, torch.tensor([1.0, 0.0, 1.0, 0.0]))


def test_heatmap_and_scale_losses_are_masked_to_positives():
    net = CorrespondenceNet(CONFIGS["small"])
    scan, cad, heat, scale, label = _batch()
    out = net(scan, cad)
    full = correspondence_loss(out, heat, scale, label)
    out2 = {k: v.clone() for k, v in out.items()}
    out2["heatmap_logits"][2:] += 100.0  # negatives' heatmaps and scales do not count
    out2["scale"][2:] += 100.0
    masked = correspondence_loss(out2, heat, scale, label)
    assert torch.isclose(full["heatmap"], masked["heatmap"]) and torch.isclose(full["scale"], masked["scale"])
    assert full["total"].item() == pytest.approx(
        full["heatmap"].item() + 0.1 * full["compat"].item() + 0.2 * full["scale"].item(), rel=1e-5)
    none = correspondence_loss(out, heat, scale, torch.zeros(4))
    assert none["heatmap"].item() == 0 and none["scale"].item() == 0 and none["compat"].item() > 0


def test_the_positive_level_decides_which_target_voxels_the_bce_weighs_64_times():
    heat = torch.zeros(1, 32, 32, 32)
    heat[0, 5, 5, 5], heat[0, 9, 9, 9] = 1.0, 0.1  # a peak and a voxel of a Gaussian's tail
    out = {"compat_logit": torch.zeros(1), "scale": torch.ones(1, 3),
           "heatmap_logits": torch.zeros(1, 32, 32, 32, requires_grad=True)}

    def gradient(level):
        loss = correspondence_loss(out, heat, torch.ones(1, 3), torch.ones(1), positive_level=level)["heatmap"]
        return torch.autograd.grad(loss, out["heatmap_logits"])[0][0]

    # Only the BCE weight differs (the NLL term is the same): at logit 0 its gradient on a voxel is
    # (0.5 - target) x weight / 32^3, so the tail voxel's weight drops from 64 to 1 and nothing else moves.
    difference = gradient(0.05) - gradient(0.25)
    assert float(difference[9, 9, 9]) == pytest.approx(63 * 0.4 / 32 ** 3, rel=1e-4)
    difference[9, 9, 9] = 0
    assert float(difference.abs().max()) < 1e-9


def test_the_dice_term_is_one_minus_the_sharpened_soft_f1_over_the_batch_positives():
    heat = torch.zeros(3, 32, 32, 32)
    heat[:, 4:7, 4:7, 4:7] = 1.0
    heat[:, 3, 4:7, 4:7] = 0.4  # a blurred rim under the F1's level of 0.5: not a target voxel
    label = torch.tensor([1.0, 1.0, 0.0])
    logits = torch.full((3, 32, 32, 32), -30.0)
    logits[0, 4:7, 4:7, 4:7] = 2.0           # the first positive on its target
    logits[1, 20:23, 4:7, 4:7] = 1.0         # the second elsewhere, weakly on its target
    logits[1, 4:7, 4:7, 4:7] = -2.0
    logits[:2, 3, 4:7, 4:7] = 0.0            # both at one half on the rim
    logits[2] = 5.0                          # the negative's heatmap does not count
    logits.requires_grad_(True)
    out = {"compat_logit": torch.zeros(3), "scale": torch.ones(3, 3), "heatmap_logits": logits}
    plain = correspondence_loss(out, heat, torch.ones(3, 3), label)["heatmap"]
    with_dice = correspondence_loss(out, heat, torch.ones(3, 3), label, dice=0.5)["heatmap"]
    # Pooled over both positives, as the F1 pools its counts: 27 target voxels each.
    s1, s2, s3 = (torch.sigmoid(torch.tensor(4 * x)).item() for x in (2.0, 1.0, -2.0))
    soft_f1 = 2 * 27 * (s1 + s3) / (27 * (s1 + s2 + s3) + 2 * 9 * 0.5 + 54)
    assert (with_dice - plain).item() == pytest.approx(0.5 * (1 - soft_f1), abs=1e-5)
    gradient = torch.autograd.grad(with_dice - plain, logits)[0]
    assert gradient[0, 5, 5, 5] < 0 and gradient[1, 5, 5, 5] < 0  # target voxels pushed up
    assert gradient[1, 21, 5, 5] > 0 and gradient[0, 3, 5, 5] > 0  # the wrong place and the rim down
    assert gradient[2].abs().max() == 0
    with pytest.raises(ValueError, match="Dice weight"):
        train("unused", "unused", TrainSettings(dice=-1.0))


def test_metrics_on_hand_made_predictions():
    m = CorrespondenceMetrics()
    logits = torch.full((3, 32, 32, 32), -10.0)
    logits[0, 5:7, 5, 5] = 10.0          # positive: one voxel right, one wrong
    logits[2, 0, 0, 0] = 10.0            # negative, rejected by compatibility: ignored
    heat = torch.zeros(3, 32, 32, 32)
    heat[0, 5, 5, 5] = heat[0, 9, 9, 9] = 1.0
    out = {"heatmap_logits": logits, "compat_logit": torch.tensor([5.0, 2.0, -5.0]), "scale": torch.ones(3, 3)}
    m.add(out, heat, torch.full((3, 3), 2.0), torch.tensor([1.0, 0.0, 0.0]))
    s = m.summary()
    assert tuple(m.counts) == (1, 1, 1) and s["heatmap_f1"] == pytest.approx(0.5)
    assert s["compat_ap"] == pytest.approx(1.0) and s["scale_error_percent"] == pytest.approx(50.0)
    m2 = CorrespondenceMetrics()
    out["compat_logit"] = torch.tensor([-1.0, 2.0, -5.0])  # the positive ranked second of three
    m2.add(out, heat, torch.full((3, 3), 2.0), torch.tensor([1.0, 0.0, 0.0]))
    assert m2.summary()["compat_ap"] == pytest.approx(0.5)
    # The positive is rejected now: the F1 loses its heatmap, the positives' own F1 keeps it.
    assert m2.summary()["heatmap_f1"] == 0.0 and m2.summary()["heatmap_f1_positives"] == pytest.approx(0.5)
    m3 = CorrespondenceMetrics()  # negatives only: nothing to rank
    m3.add(out, heat, torch.full((3, 3), 2.0), torch.zeros(3))
    assert m3.summary()["compat_ap"] is None and m3.summary()["scale_error_percent"] is None

    # A network trained without the compatibility loss (the -CP ablation) rejects nothing: the
    # pair the score would reject counts too, and there is no score to rank or to be accurate with.
    no_cp = CorrespondenceMetrics(compatibility=False, scale=False)
    out["heatmap_logits"][2, 5, 5, 5] = 10.0  # the rejected negative now predicts one voxel
    no_cp.add(out, heat, torch.full((3, 3), 2.0), torch.tensor([1.0, 0.0, 0.0]))
    s = no_cp.summary()
    assert tuple(no_cp.counts) == (1, 3, 1) and s["heatmap_f1"] == pytest.approx(2 / 6)
    assert s["heatmap_f1_positives"] == pytest.approx(0.5)  # the negatives' blobs are not the heatmaps' own errors
    assert s["compat_ap"] is None and s["compat_accuracy"] is None and s["scale_error_percent"] is None


def test_the_ablation_switches_take_their_terms_out_of_the_gradient():
    torch.manual_seed(0)
    net = CorrespondenceNet(CONFIGS["small"])
    scan, cad, heat, scale, label = _batch()

    def gradients(switches):
        net.zero_grad(set_to_none=True)
        correspondence_loss(net(scan, cad), heat, scale, label, switches)["total"].backward()
        return {name: 0.0 if p.grad is None else float(p.grad.abs().sum()) for name, p in net.named_parameters()}

    def head(grads, prefix):
        return sum(v for k, v in grads.items() if k.startswith(prefix))

    full = gradients(LossSwitches())
    ablated = gradients(LossSwitches(compat=False, scale=False))
    assert head(full, "compatibility.") > 0 and head(full, "scale.") > 0
    assert head(ablated, "compatibility.") == 0 and head(ablated, "scale.") == 0
    assert head(ablated, "decoder.") == pytest.approx(head(full, "decoder."), rel=1e-5)  # the heatmap term alone


def test_training_without_symmetry_targets_one_of_the_symmetric_points(tiny_samples):
    store = SampleStore(tiny_samples / "samples")
    symmetric = [i for i in np.flatnonzero(store.label > 0) if store.syms[int(store.cad[i])] != "__SYM_NONE"]
    assert symmetric, "the fixture holds a positive of a rotation-symmetric model"
    i = int(symmetric[0])

    def peaks(heat):  # the tops of the Gaussians: the target point and its copies
        from scipy.ndimage import maximum_filter
        return int(((heat == maximum_filter(heat, size=3)) & (heat > 0.5)).sum())

    with_copies, without = store.sample(i)["heatmap"], store.sample(i, symmetric=False)["heatmap"]
    assert peaks(without) == 1 and peaks(with_copies) > 1
    assert without.max() == pytest.approx(with_copies.max()) and np.all(with_copies >= without - 1e-6)


def test_otsu_splits_two_groups():
    values = np.concatenate([np.random.default_rng(0).normal(0.1, 0.03, 500), np.random.default_rng(1).normal(0.8, 0.05, 100)])
    t = otsu_threshold(values)
    assert 0.25 < t < 0.65


@pytest.fixture(scope="module")
def tiny_samples(tmp_path_factory):
    from scan2cad.model.samples import make_samples
    from scan2cad.synth.dataset import SynthSettings, make_dataset

    root = tmp_path_factory.mktemp("model")
    make_dataset(root / "data", SynthSettings(scenes=2, seed=6, models_per_family=3, frames=30, image_width=96,
                                              write_vox=False), workers=1, progress=False)
    ids = (root / "data" / "splits" / "train.txt").read_text().split() + \
        (root / "data" / "splits" / "test.txt").read_text().split()
    make_samples(root / "data", root / "samples", ids[:1], workers=1, progress=False, cache_dir=root / "cache")
    return root


def test_training_runs_logs_checkpoints_and_resumes(tiny_samples):
    settings = TrainSettings(steps=6, batch=4, pretrain_steps=5, checkpoint_every=3, validate_every=3, val_samples=16)
    run = tiny_samples / "run"
    info = train(tiny_samples / "samples", run, settings, val_samples=tiny_samples / "samples", progress=False)
    assert info["steps"] == 6 and info["device"] == "cpu"
    assert (run / "weights.pt").is_file() and (run / "curves.png").stat().st_size > 5000
    rows = (run / "train_log.csv").read_text().splitlines()
    assert rows[0].startswith("step,lr,loss") and len(rows) == 7
    assert len((run / "val_log.csv").read_text().splitlines()) == 3
    # An interrupted run resumes from its checkpoint and ends where an uninterrupted one does.
    straight = tiny_samples / "straight"
    train(tiny_samples / "samples", straight, settings, progress=False)
    cut = tiny_samples / "cut"
    train(tiny_samples / "samples", cut, TrainSettings(**{**settings.__dict__, "steps": 6, "max_minutes": 0.0}), progress=False)
    assert len((cut / "train_log.csv").read_text().splitlines()) == 2  # stopped after one step
    with pytest.raises(ValueError, match="other settings"):
        train(tiny_samples / "samples", cut, TrainSettings(**{**settings.__dict__, "lr": 5e-4}), progress=False)
    # A larger time budget (here none) is not another run: the run goes on from its checkpoint.
    train(tiny_samples / "samples", cut, settings, progress=False)
    assert len((cut / "train_log.csv").read_text().splitlines()) == 7
    assert json.loads((cut / "settings.json").read_text())["max_minutes"] is None
    a, _ = weights_io.load_weights(straight / "weights.pt")
    for other in (run, cut):
        b, _ = weights_io.load_weights(other / "weights.pt")
        for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
            assert torch.equal(x, y), (other.name, k)  # the same seed, the same run


def test_training_validation_logs_the_f1_of_models_without_symmetry(tiny_samples, tmp_path):
    from scan2cad.model.evaluate import evaluate_correspondences
    from scan2cad.model.train import evaluate_batches, validation_batches

    run = tmp_path / "run"
    train(tiny_samples / "samples", run, TrainSettings(steps=2, batch=4, pretrain_steps=0, val_samples=16),
          val_samples=tiny_samples / "samples", progress=False)
    header = (run / "val_log.csv").read_text().splitlines()[0].split(",")
    assert header == ["step", "heatmap_f1", "heatmap_f1_asymmetric", "heatmap_f1_positives", "compat_ap",
                      "compat_accuracy", "scale_error_percent"]
    # Over all samples the training figure is the evaluation's figure for the __SYM_NONE group.
    # An untrained network that accepts every pair: its heatmap logits lie about zero, a part of
    # them above, so the F1s are not 0.
    torch.manual_seed(0)
    net = CorrespondenceNet(CONFIGS["small"]).eval()
    with torch.no_grad():
        net.compatibility[-1].bias.fill_(3.0)
    weights_io.save_weights(tmp_path / "w.pt", net)
    figures = evaluate_batches(net, validation_batches(tiny_samples / "samples", 10 ** 6))
    evaluation = evaluate_correspondences(tiny_samples / "samples", tmp_path / "w.pt")
    by_tag = evaluation["per_symmetry"]
    assert set(by_tag) - {"__SYM_NONE"}, "the samples should hold symmetric models too"
    assert figures["heatmap_f1_asymmetric"] == pytest.approx(by_tag["__SYM_NONE"]["heatmap_f1"], rel=1e-3)
    assert figures["heatmap_f1_asymmetric"] != pytest.approx(figures["heatmap_f1"], rel=0.1)
    # The positives' own figure is logged too; with every negative accepted it differs from the pooled one.
    assert figures["heatmap_f1_positives"] == pytest.approx(evaluation["heatmap_f1_positives"], rel=1e-3)
    assert figures["heatmap_f1_positives"] != pytest.approx(figures["heatmap_f1"], rel=0.05)


def test_a_second_stage_starts_from_trained_weights_without_pretraining(tiny_samples):
    first = tiny_samples / "stage1"
    train(tiny_samples / "samples", first, TrainSettings(steps=2, batch=4, pretrain_steps=0), progress=False)
    trained, _ = weights_io.load_weights(first / "weights.pt")
    second = tiny_samples / "stage2"
    # Zero steps: the saved network is exactly the one it started from (no pre-training touched it).
    train(tiny_samples / "samples", second, TrainSettings(steps=0, batch=4, pretrain_steps=5,
                                                          init=str(first / "weights.pt")), progress=False)
    started, _ = weights_io.load_weights(second / "weights.pt")
    for (k, x), (_, y) in zip(trained.state_dict().items(), started.state_dict().items()):
        assert torch.equal(x, y), k
    assert "started from" in (second / "train.log").read_text()
    with pytest.raises(ValueError, match="'small' network as it was saved, not this run's 'paper'"):
        train(tiny_samples / "samples", tiny_samples / "stage2_paper",
              TrainSettings(config="paper", steps=0, batch=4, init=str(first / "weights.pt")), progress=False)
    assert not (tiny_samples / "stage2_paper").exists()  # a wrong --init leaves no half-made run folder


def test_a_decoder_only_stage_moves_the_decoder_and_nothing_else(tiny_samples):
    first = tiny_samples / "before_decoder_stage"
    train(tiny_samples / "samples", first, TrainSettings(steps=2, batch=4, pretrain_steps=0), progress=False)
    run = tiny_samples / "decoder_stage"
    train(tiny_samples / "samples", run, TrainSettings(steps=3, batch=4, positives=2, dice=1.0, decoder_only=True,
                                                       init=str(first / "weights.pt")), progress=False)
    before, _ = weights_io.load_weights(first / "weights.pt")
    after, _ = weights_io.load_weights(run / "weights.pt")
    decoder_moved = False
    for (k, x), (_, y) in zip(before.state_dict().items(), after.state_dict().items()):
        if k.startswith("decoder."):
            decoder_moved |= not torch.equal(x, y)
        else:
            assert torch.equal(x, y), k  # parameters and BatchNorm statistics alike
    assert decoder_moved
    with pytest.raises(ValueError, match="--init"):
        train(tiny_samples / "samples", tiny_samples / "decoder_stage_alone",
              TrainSettings(steps=1, batch=4, decoder_only=True), progress=False)


def test_freeze_pretrained_keeps_the_first_cad_blocks_as_pretraining_left_them(tiny_samples):
    # Zero steps save the network as pre-training left it (the same seed, so the same pre-training).
    pretrained_run, run = tiny_samples / "pretrained_only", tiny_samples / "pt_1_fixed"
    train(tiny_samples / "samples", pretrained_run, TrainSettings(steps=0, batch=4, pretrain_steps=5), progress=False)
    train(tiny_samples / "samples", run, TrainSettings(steps=3, batch=4, positives=2, pretrain_steps=5,
                                                       freeze_pretrained=1), progress=False)
    pretrained, _ = weights_io.load_weights(pretrained_run / "weights.pt")
    after, _ = weights_io.load_weights(run / "weights.pt")
    moved = {k for (k, x), (_, y) in zip(pretrained.state_dict().items(), after.state_dict().items())
             if not torch.equal(x, y)}
    assert not {k for k in moved if k.startswith("cad_encoder.layers.0.")}  # parameters and BatchNorm statistics
    assert {k for k in moved if k.startswith("cad_encoder.layers.1.")}
    assert {k for k in moved if k.startswith("decoder.")}
    for settings, message in ((TrainSettings(steps=1, batch=4, freeze_pretrained=4), "3 blocks"),
                              (TrainSettings(steps=1, batch=4, pretrain_steps=0, freeze_pretrained=1), "pre-training"),
                              (TrainSettings(steps=1, batch=4, freeze_pretrained=1, init=str(run / "weights.pt")),
                               "no --init")):
        with pytest.raises(ValueError, match=message):
            train(tiny_samples / "samples", tiny_samples / "pt_refused", settings, progress=False)
    assert not (tiny_samples / "pt_refused").exists()


def test_a_compiled_run_trains_the_network_an_eager_run_does(tiny_samples, monkeypatch):
    # SGD, whose steps are proportional to the gradients: Adam's normalised steps would turn the
    # rounding of near-zero gradients (a convolution's under a BatchNorm) into whole steps.
    settings = TrainSettings(steps=1, batch=4, positives=2, pretrain_steps=0, optimizer="sgd")
    train(tiny_samples / "samples", tiny_samples / "eager", settings, progress=False)
    train(tiny_samples / "samples", tiny_samples / "compiled", TrainSettings(**{**settings.__dict__, "compile": True}),
          progress=False)
    losses = [np.loadtxt(tiny_samples / run / "train_log.csv", delimiter=",", skiprows=1, ndmin=2)[:, 2]
              for run in ("eager", "compiled")]
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-4)  # the same forward pass, to rounding
    torch.manual_seed(settings.seed)
    start = CorrespondenceNet().state_dict()  # the seeded initial network both runs began from
    eager, _ = weights_io.load_weights(tiny_samples / "eager" / "weights.pt")
    compiled, _ = weights_io.load_weights(tiny_samples / "compiled" / "weights.pt")
    for (k, e), (_, c) in zip(eager.state_dict().items(), compiled.state_dict().items()):
        if e.is_floating_point():
            # The saved parameters and BatchNorm statistics are the ones the compiled pass trained (an
            # untrained tensor reads 1); rounding moves a near-zero gradient by up to a tenth here.
            step = float((e - start[k]).norm())
            assert float((c - e).norm()) <= 0.3 * step + 1e-7, k
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(RuntimeError, match="C\\+\\+ compiler"):
        train(tiny_samples / "samples", tiny_samples / "no_compiler", TrainSettings(**{**settings.__dict__, "compile": True}),
              progress=False)
    assert not (tiny_samples / "no_compiler").exists()  # said before the samples load and the run folder is made


def test_training_refuses_a_device_it_cannot_compute_on(tiny_samples, monkeypatch):
    settings = TrainSettings(steps=1, batch=4, pretrain_steps=0)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device, message in (("cuda", "sees no CUDA GPU"), ("gpu0", "not a torch device name"), ("meta", "cpu or cuda")):
        with pytest.raises(ValueError, match=message):
            train(tiny_samples / "samples", tiny_samples / "no_device", settings, progress=False, device=device)
    assert not (tiny_samples / "no_device").exists()  # said before the samples load and the run folder is made


def test_training_batches_mix_all_scans_and_resume_mid_sequence(tiny_samples):
    store = SampleStore(tiny_samples / "samples")
    whole = _batches(store, 4, 0, True, True)
    first = [next(whole) for _ in range(len(store) // 4 + 2)]  # into the second epoch
    resumed = _batches(store, 4, 0, True, True, start_step=len(first) - 3)
    for a, b in zip(first[-3:], [next(resumed) for _ in range(3)]):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    # One epoch visits every sample once: its scan crops (before rotation) sum to the store's.
    unrotated = _batches(store, 1, 0, False, True)
    total = sum(float(next(unrotated)[0].double().sum()) for _ in range(len(store)))
    assert total == pytest.approx(sum(float(store.sample(i)["scan"].astype(np.float64).sum()) for i in range(len(store))))


def test_batches_made_by_several_threads_are_the_batches_one_thread_makes(tiny_samples):
    store = SampleStore(tiny_samples / "samples")
    one = _batches(store, 8, 0, True, True, start_step=2, positives=2, stretch=0.3)
    three = _batches(store, 8, 0, True, True, start_step=2, positives=2, stretch=0.3, workers=3)
    for _ in range(10):  # past the three threads' first window of batches made ahead
        assert all(torch.equal(x, y) for x, y in zip(next(one), next(three)))


def test_one_store_over_several_folders_keeps_every_sample_and_each_model_once(tiny_samples, tmp_path):
    from scan2cad.model.samples import make_samples

    root = tiny_samples
    ids = [i for split in ("train", "test") for i in (root / "data" / "splits" / f"{split}.txt").read_text().split()]
    other_scan = ids[1:2]  # the fixture's samples are of ids[0]
    make_samples(root / "data", tmp_path / "b", other_scan, workers=1, progress=False, cache_dir=root / "cache")
    a, b = SampleStore(root / "samples"), SampleStore(tmp_path / "b")
    both = SampleStore([root / "samples", tmp_path / "b"])
    assert len(both) == len(a) + len(b) and len(b) > 0
    assert sorted(both.keys) == sorted(set(a.keys) | set(b.keys)) and len(both.dfs) == len(both.keys)
    for i in range(0, len(b), 3):  # the second folder's samples follow the first's, unchanged
        x, y = b.sample(i), both.sample(len(a) + i)
        assert x["cad_key"] == y["cad_key"] and x["label"] == y["label"]
        assert all(np.array_equal(x[k], y[k]) for k in ("scan", "cad", "heatmap", "scale"))
    # Held compressed, each distinct crop once: far less than the raw int8 crops.
    assert both.held_bytes < 0.4 * len(both) * 64 ** 3
    # A model id that two libraries both use for different shapes cannot be told apart: an error.
    shutil.copytree(tmp_path / "b", tmp_path / "c")
    with np.load(tmp_path / "c" / "cads.npz") as z:
        fields = {k: z[k] for k in z.files}
    fields["dfs"], fields["centred_dfs"] = fields["dfs"] + 1.0, fields["centred_dfs"] + 1.0
    np.savez(tmp_path / "c" / "cads.npz", **fields)
    with pytest.raises(ValueError, match="another distance field"):
        SampleStore([tmp_path / "b", tmp_path / "c"])
    # The command line trains on both folders at once.
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "train", "--data", str(root / "samples"), str(tmp_path / "b"),
                           "--out", str(tmp_path / "run"), "--steps", "2", "--batch", "4", "--pretrain-steps", "2"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    _, info = weights_io.load_weights(tmp_path / "run" / "weights.pt")
    assert info["samples"] == [str(root / "samples"), str(tmp_path / "b")] and info["steps"] == 2


def test_weights_load_without_pickle_and_are_checked(tmp_path):
    net = CorrespondenceNet(CONFIGS["small"])
    path = weights_io.save_weights(tmp_path / "w.pt", net, {"note": "test"})
    back, info = weights_io.load_weights(path)
    assert info == {"note": "test"} and not back.training
    data = torch.load(path, weights_only=True)
    data["state_dict"].pop(next(iter(data["state_dict"])))
    torch.save(data, tmp_path / "broken.pt")
    with pytest.raises(weights_io.WeightsError, match="1 missing"):
        weights_io.load_weights(tmp_path / "broken.pt")
    data["config"]["bottleneck"] = "many"
    torch.save({**data, "format": "other"}, tmp_path / "other.pt")
    with pytest.raises(weights_io.WeightsError, match="not a scan2cad weights file"):
        weights_io.load_weights(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(weights_io.WeightsError, match="not a readable weights file"):
        weights_io.load_weights(tmp_path / "junk.pt")


def test_a_device_torch_cannot_use_is_named_as_such_not_blamed_on_the_weights(monkeypatch):
    from scan2cad.model.inference import Predictor

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for load in (lambda d: weights_io.load_weights(device=d), lambda d: Predictor(device=d)):
        for device, message in (("cuda", "sees no CUDA GPU"), ("gpu", "not a torch device name"),
                                ("meta", "runs on cpu or cuda")):
            with pytest.raises(ValueError, match=message) as refused:
                load(device)
            assert not isinstance(refused.value, weights_io.WeightsError)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match="has 1 CUDA GPU"):
        Predictor(device="cuda:1")
    assert Predictor(device=torch.device("cpu")).device == torch.device("cpu")


def test_predictor_encodes_once_and_decodes_only_kept_pairs():
    from scan2cad.core.scan_sdf import ScanSDF

    net = CorrespondenceNet(CONFIGS["small"]).eval()
    calls = {"decoder": 0}
    original = net.decoder.forward

    def counting(z, *skips):
        calls["decoder"] += len(z)
        return original(z, *skips)

    net.decoder.forward = counting
    grid = np.indices((40, 40, 40)).reshape(3, -1).T * 0.03
    sdf = np.clip(np.linalg.norm(grid - 0.6, axis=1) - 0.3, -0.15, 0.15).reshape(40, 40, 40).astype(np.float32)
    scan = ScanSDF(sdf, np.ones_like(sdf, bool), np.diag([0.03, 0.03, 0.03, 1.0]))
    keypoints = np.array([[0.6, 0.6, 0.9], [0.9, 0.6, 0.6], [0.6, 0.3, 0.6]])
    dfs = np.random.default_rng(0).uniform(0, 5, (4, 32, 32, 32)).astype(np.float32)
    pred = Predictor(net).predict(scan, keypoints, dfs, min_compatibility=0.0)
    assert pred.compatibility.shape == (3, 4)
    assert calls["decoder"] == len(pred.pairs) == np.sum(pred.compatibility >= pred.threshold)
    assert pred.heatmaps.shape == (len(pred.pairs), 32, 32, 32) and pred.scales.shape == (len(pred.pairs), 3)
    # Compatibilities from the split path equal the full network's.
    from scan2cad.model.samples import scan_crop

    crops = torch.from_numpy(np.stack([scan_crop(scan, p) for p in keypoints]))
    with torch.no_grad():
        full = torch.sigmoid(net(crops, torch.from_numpy(dfs[[1, 1, 1]]))["compat_logit"]).numpy()
    assert np.allclose(full, pred.compatibility[:, 1], atol=1e-5)


def test_shipped_weights_load_and_say_how_they_were_made():
    if not weights_io.SHIPPED.is_file():
        pytest.skip("no shipped weights in this checkout")
    net, info = weights_io.load_weights()
    assert info["steps"] > 0 and info["settings"]["config"] == net.config.name
    assert weights_io.SHIPPED.stat().st_size < 30 * 2 ** 20


def test_eval_correspondences_cli_writes_the_contract(tiny_samples, tmp_path):
    net = CorrespondenceNet(CONFIGS["small"])
    weights_io.save_weights(tmp_path / "w.pt", net)
    out = tmp_path / "eval.json"
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "eval-correspondences", "--samples",
                           str(tiny_samples / "samples"), "--weights", str(tmp_path / "w.pt"), "--json", str(out),
                           "--limit", "40"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert 0 <= data["heatmap_f1"] <= 1 and 0 <= data["compat_ap"] <= 1 and data["n_samples"] == 40
    # The same figures per class of CAD model; the classes split the samples between them.
    per_class = data["per_class"]
    assert per_class and set(per_class) <= {"bathtub", "bookshelf", "cabinet", "chair", "display", "sofa", "table",
                                            "trash bin", "other"}
    assert sum(f["n_samples"] for f in per_class.values()) == 40
    assert sum(f["n_positive"] for f in per_class.values()) == data["n_positive"]
    assert all((f["compat_ap"] is None) == (f["n_positive"] == 0) for f in per_class.values())
    assert any(line.split()[:1] == [name.split()[0]] for line in proc.stdout.splitlines() for name in per_class)
    # And per symmetry tag, with the target voxels each group brings to the pooled F1.
    per_symmetry = data["per_symmetry"]
    assert per_symmetry and set(per_symmetry) <= {"__SYM_NONE", "__SYM_ROTATE_UP_2", "__SYM_ROTATE_UP_4",
                                                  "__SYM_ROTATE_UP_INF"}
    assert sum(f["n_samples"] for f in per_symmetry.values()) == 40
    assert sum(f["target_voxels"] for f in per_symmetry.values()) == data["target_voxels"] > 0
    assert any(line.split()[:1] == [name] for line in proc.stdout.splitlines() for name in per_symmetry)

    # Weights trained without the compatibility loss are scored on every pair, with no AP.
    weights_io.save_weights(tmp_path / "no_cp.pt", net, {"settings": {"compat": False, "scale": True}})
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "eval-correspondences", "--samples",
                           str(tiny_samples / "samples"), "--weights", str(tmp_path / "no_cp.pt"), "--json", str(out),
                           "--limit", "40"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["compat_ap"] is None and "pr_curve" not in data and "compatibility not trained" in proc.stdout


def test_shards_keep_each_distinct_crop_once_and_shards_of_the_layout_before_read_the_same(tiny_samples, tmp_path):
    import zlib

    from scan2cad.model.samples import iterate_samples

    folder = tiny_samples / "samples"
    shard = next(p for p in sorted(folder.glob("*.npz")) if p.name != "cads.npz")
    with np.load(shard) as z:
        fields = {k: z[k] for k in z.files}
    index, ends = fields["crop_index"], fields["crop_ends"]
    # A keypoint's crop pairs with several models, and is stored once for all of them.
    assert len(ends) == index.max() + 1 < len(index)
    starts = np.concatenate([[0], ends[:-1]])
    distinct = [np.frombuffer(zlib.decompress(fields["crop_bytes"][a:b].tobytes()), dtype=np.int8)
                for a, b in zip(starts, ends)]
    assert len({d.tobytes() for d in distinct}) == len(distinct)
    # The layout before: every sample's crop in one deflated array.
    old = tmp_path / "old"
    shutil.copytree(folder, old)
    crops = np.stack([distinct[i].reshape(64, 64, 64) for i in index])
    rest = {k: v for k, v in fields.items() if k not in ("crop_index", "crop_bytes", "crop_ends")}
    np.savez_compressed(old / shard.name, crops=crops, **rest)
    a, b = SampleStore(folder), SampleStore(old)
    assert a._crops == b._crops and np.array_equal(a.crop_index, b.crop_index) and np.array_equal(a.label, b.label)
    for x, y in zip(iterate_samples(folder, shuffle=False), iterate_samples(old, shuffle=False)):
        assert np.array_equal(x["scan"], y["scan"]) and x["cad_key"] == y["cad_key"]
        assert np.array_equal(x["heatmap"], y["heatmap"])
    assert np.array_equal(a.crop(len(index) - 1), crops[-1])  # the store numbers the first shard's samples first


def test_samples_give_the_cad_fields_the_pipeline_feeds_the_network(tiny_samples, tmp_path):
    from scan2cad.core.cad_df import cad_to_df_grid
    from scan2cad.core.datasets import Dataset
    from scan2cad.core.pipeline import load_cad_model
    from scan2cad.model.samples import iterate_samples

    centred, as_filed = SampleStore(tiny_samples / "samples"), SampleStore(tiny_samples / "samples", cad_frame="file")
    library = Dataset(tiny_samples / "data").library()
    for c, key in enumerate(centred.keys):
        model = load_cad_model(library.get(*key.split("_", 1)).path, *key.split("_", 1), cache_dir=tmp_path)
        # The very field the pipeline computes (stored as float16), and the centre it puts at the origin.
        assert np.allclose(centred.dfs[c], model.df, atol=0.01 * model.df.max())
        assert np.allclose(centred.centres[c], 0, atol=1e-6) and not np.allclose(as_filed.centres[c], 0, atol=1e-3)
        assert not np.allclose(as_filed.dfs[c], model.df, atol=0.1)
    positives = np.flatnonzero(centred.label > 0)
    for i in positives[::7]:
        a, b = centred.sample(int(i)), as_filed.sample(int(i))
        assert np.array_equal(a["scan"], b["scan"]) and np.allclose(a["scale"], b["scale"])
        # The target sits on the model's surface in either frame: where its field is near zero.
        for s, store in ((a, centred), (b, as_filed)):
            peak = np.unravel_index(np.argmax(s["heatmap"]), s["heatmap"].shape)
            assert s["cad"][peak] < 1.5
        moved = cad_to_df_grid(centred.kp_cad[i][None])[0] - cad_to_df_grid(as_filed.kp_cad[i][None])[0]
        assert np.allclose(moved, cad_to_df_grid(-as_filed.centres[int(centred.cad[i])][None])[0]
                           - cad_to_df_grid(np.zeros((1, 3)))[0], atol=1e-4)
    # Evaluation streams the same samples as training holds.
    streamed = next(s for s in iterate_samples(tiny_samples / "samples", shuffle=False) if s["label"])
    first = centred.sample(int(positives[0]))
    assert np.array_equal(streamed["scan"], first["scan"]) and np.array_equal(streamed["cad"], first["cad"])
    assert np.array_equal(streamed["heatmap"], first["heatmap"]) and np.allclose(streamed["scale"], first["scale"])
    # A folder made before the centred fields were stored says so, and still reads in the file frame.
    old = tmp_path / "old"
    shutil.copytree(tiny_samples / "samples", old)
    with np.load(old / "cads.npz") as z:
        np.savez(old / "cads.npz", **{k: z[k] for k in z.files if k not in ("centred_dfs", "to_cad")})
    with pytest.raises(ValueError, match="make it again"):
        SampleStore(old)
    assert len(SampleStore(old, cad_frame="file")) == len(centred)
    # Validation samples cached beside a dataset that way are made again when asked for.
    from scan2cad.model.evaluate import validation_samples

    assert validation_samples(tiny_samples / "data", "train", cache=old) == old
    assert len(SampleStore(old)) > 0


def test_balanced_batches_hold_the_positives_asked_for_and_resume():
    labels = np.array([1] * 30 + [0] * 70)
    plan = _balanced_plan(labels, 16, 10, 0, 0)
    batches = [next(plan) for _ in range(7)]
    assert [int(labels[i].sum()) for i, _ in batches] == [10] * 7
    # One epoch (three batches) passes over every positive once; negatives do not repeat
    # before their own pass is spent.
    assert sorted(np.concatenate([i[:10] for i, _ in batches[:3]])) == list(range(30))
    negatives = np.concatenate([i[10:] for i, _ in batches[:11]])
    assert len(set(negatives)) == len(negatives) and labels[negatives].sum() == 0
    resumed = next(_balanced_plan(labels, 16, 10, 0, 5))
    assert np.array_equal(resumed[0], batches[5][0]) and np.array_equal(resumed[1], batches[5][1])
    with pytest.raises(ValueError, match="31 positives"):
        next(_balanced_plan(labels, 40, 31, 0, 0))


def test_a_stretched_cad_model_is_the_same_object_in_the_scan(tiny_samples):
    from scipy.ndimage import map_coordinates

    from scan2cad.core.cad_df import cad_to_df_grid

    store = SampleStore(tiny_samples / "samples")
    i = int(np.flatnonzero(store.label > 0)[0])
    c = int(store.cad[i])
    centre, kp, scale = store.centres[c], store.kp_cad[i].astype(np.float64), store.scale[i]
    factors = np.array([1.25, 0.8, 1.1])
    df, kp2, scale2 = stretch_cad(store.dfs[c], kp, scale, centre, factors)
    # Placed with its new scale, the stretched model's corresponding point is where the original's was.
    assert np.allclose(scale2 * (kp2 - centre), scale * (kp - centre), atol=1e-5)
    # Its surface is the original surface stretched: stretched surface voxels map back onto it.
    g = cad_to_df_grid(centre[None])[0]
    surface = np.argwhere(df < 0.5)
    back = g + (surface - g) / factors
    assert len(surface) > 50 and np.median(map_coordinates(store.dfs[c], back.T, order=1)) < 0.6

    # Drawn factors keep the surface in the DF box and x = z for rotation-symmetric models.
    low, high = store.surface_extent(c)
    rng = np.random.default_rng(0)
    for sym in ("__SYM_NONE", "__SYM_ROTATE_UP_4"):
        for _ in range(20):
            f = draw_stretch(rng, 0.4, centre, low, high, sym)
            assert np.all((f >= 1 / 1.4 - 1e-9) & (f <= 1.4 + 1e-9))
            for bound in (low, high):  # inside [0.5, 30.5] on each axis, or no further out than before
                moved = g + f * (bound - g)
                assert np.all(moved >= np.minimum(0.5, bound) - 1e-6) and np.all(moved <= np.maximum(30.5, bound) + 1e-6)
            assert sym == "__SYM_NONE" or f[0] == f[2]


def test_stretch_changes_half_the_cad_fields_only_and_resumes(tiny_samples):
    store = SampleStore(tiny_samples / "samples")
    plain = _batches(store, 8, 0, True, True, positives=2)
    stretched = _batches(store, 8, 0, True, True, positives=2, stretch=0.3)
    batches = [(next(plain), next(stretched)) for _ in range(6)]
    changed = []
    for (scan, cad, _, _, label), (scan2, cad2, heat2, _, label2) in batches:
        assert torch.equal(scan, scan2) and torch.equal(label, label2)
        changed += [not torch.equal(a, b) for a, b in zip(cad, cad2)]
        for heat, positive in zip(heat2, label > 0.5):
            assert (float(heat.max()) > 0.5) == bool(positive)  # a positive's target stays on its grid
    assert 0.25 < np.mean(changed) < 0.75
    resumed = next(_batches(store, 8, 0, True, True, start_step=4, positives=2, stretch=0.3))
    assert all(torch.equal(x, y) for x, y in zip(resumed, batches[4][1]))
