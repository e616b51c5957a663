import math

import numpy as np
import pytest
import torch

from ace_tasks import vae, vae_training
from configs.schema import VAEConfig

TINY = VAEConfig(base_channels=8, fc_dim=32, batch_size=8, max_epochs=12, min_epochs=12,
                 lr_schedule=((0, 3e-3),), beta_max=0.5, beta_max_epoch=4, beta_steps=2, dm_step=1.0,
                 rec_reference_size=None, val_fraction=0.2, steps_reference_pairs=None)


def tiny_pairs(n=32, size=16, seed=0):
    """Two kinds of images (dark / bright squares); similar pairs share a kind, action pairs differ."""
    rng = np.random.default_rng(seed)
    kind1 = rng.integers(0, 2, n)
    is_action = np.arange(n) % 2 == 0
    kind2 = np.where(is_action, 1 - kind1, kind1)

    def render(kind):
        img = rng.integers(0, 30, (size, size, 3))
        if kind:
            img[4:12, 4:12] = 220
        return img.astype(np.uint8)

    img1 = np.stack([render(k) for k in kind1])
    img2 = np.stack([render(k) for k in kind2])
    return img1, img2, is_action


def test_shapes():
    m = vae.build_vae(32, VAEConfig(base_channels=8, fc_dim=32))
    x = torch.rand(4, 3, 32, 32)
    recon, mu, logvar, z = m(x, torch.Generator().manual_seed(0))
    assert recon.shape == (4, 3, 32, 32) and mu.shape == (4, 16) and z.shape == (4, 16)
    assert 0.0 <= recon.min() and recon.max() <= 1.0
    with pytest.raises(ValueError, match="pass a generator"):  # never the global generator
        m(x)
    with pytest.raises(ValueError, match="power-of-two"):
        vae.build_vae(48, VAEConfig())
    imgs = np.zeros((5, 32, 32, 3), np.uint8)
    assert vae.encode_images(m, imgs, batch_size=2).shape == (5, 16)
    assert vae.decode_latents(m, np.zeros((3, 16))).shape == (3, 32, 32, 3)


def test_schedules():
    cfg = VAEConfig(beta_max=2.0, beta_max_epoch=400, beta_steps=100, lr_schedule=((0, 1e-3), (20, 1e-4), (300, 1e-5)),
                    max_epochs=1000, min_epochs=501)
    beta_at, lr_at = vae_training.beta_at, vae_training.lr_at
    assert beta_at(0, cfg) == 0.0 and beta_at(3, cfg) == 0.0
    assert beta_at(4, cfg) == pytest.approx(0.02) and beta_at(400, cfg) == 2.0 and beta_at(900, cfg) == 2.0
    assert lr_at(19, cfg) == 1e-3 and lr_at(20, cfg) == 1e-4 and lr_at(500, cfg) == 1e-5


def test_loss_falls_and_action_pairs_end_farther_apart_than_similar_pairs():
    img1, img2, is_action = tiny_pairs()
    res = vae_training.train_vae(vae_training.PairTensors.from_arrays(img1, img2, is_action), 16, TINY, seed=0)
    h = res.history
    assert h[-1]["train_rec"] < 0.5 * h[0]["train_rec"]
    model = res.model
    z1, z2 = vae.encode_images(model, img1), vae.encode_images(model, img2)
    d = np.abs(z1 - z2).sum(1)
    assert d[is_action].mean() > 2 * d[~is_action].mean()
    assert h[-1]["dm"] > 0  # d_m grew while the classes overlapped
    assert not model.training


def test_same_seed_same_numbers_and_resume_from_checkpoint(tmp_path):
    img1, img2, is_action = tiny_pairs(n=16)
    data = vae_training.PairTensors.from_arrays(img1, img2, is_action)
    cfg = TINY.model_copy(update={"max_epochs": 4, "min_epochs": 4})
    a = vae_training.train_vae(data, 16, cfg, seed=3)
    b = vae_training.train_vae(data, 16, cfg, seed=3)
    assert a.history == b.history
    c = vae_training.train_vae(data, 16, cfg, seed=4)
    assert c.history != a.history
    # interrupted after 2 epochs, then resumed from the checkpoint: the same result
    ck = tmp_path / "ck.pt"
    vae_training.train_vae(data, 16, cfg.model_copy(update={"max_epochs": 2, "min_epochs": 2}), seed=3, checkpoint=ck)
    resumed = vae_training.train_vae(data, 16, cfg, seed=3, checkpoint=ck)
    assert len(resumed.history) == 4
    assert [round(h["train_loss"], 4) for h in resumed.history] == [round(h["train_loss"], 4) for h in a.history]
    sa, sr = a.model.state_dict(), resumed.model.state_dict()
    assert all(torch.allclose(sa[k].float(), sr[k].float(), atol=1e-5) for k in sa)


def test_warm_start_continues_weights_schedules_and_dm(tmp_path):
    img1, img2, is_action = tiny_pairs(n=16)
    data = vae_training.PairTensors.from_arrays(img1, img2, is_action)
    cfg = TINY.model_copy(update={"max_epochs": 3, "min_epochs": 3, "lr_schedule": ((0, 3e-3), (3, 0.0))})
    base = vae_training.train_vae(data, 16, cfg, seed=1)
    assert base.end_epoch == 3 and base.dm == pytest.approx(2.0)  # grown after epochs 1 and 2
    init = vae_training.WarmStart(base.model.state_dict(), epoch=base.end_epoch, dm=base.dm)
    more = cfg.model_copy(update={"max_epochs": 5, "min_epochs": 5})
    cont = vae_training.train_vae(data, 16, more, seed=1, init=init)
    # two more epochs, at the schedules' epochs 3 and 4 (learning rate 0 there: weights stay)
    assert len(cont.history) == 2 and cont.end_epoch == 5
    assert [h["lr"] for h in cont.history] == [0.0, 0.0] and [h["dm"] for h in cont.history] == [2.0, 3.0]
    assert cont.history[0]["beta"] == vae_training.beta_at(3, cfg) and cont.dm == pytest.approx(4.0)
    before, after = dict(base.model.named_parameters()), dict(cont.model.named_parameters())
    assert all(torch.equal(before[k], after[k]) for k in before)
    # with a learning rate the update moves the weights, deterministically, and resumes too
    moving = more.model_copy(update={"lr_schedule": ((0, 3e-3),)})
    a = vae_training.train_vae(data, 16, moving, seed=1, init=init)
    b = vae_training.train_vae(data, 16, moving, seed=1, init=init)
    assert a.history == b.history
    assert not torch.equal(dict(a.model.named_parameters())["mu.weight"], before["mu.weight"])
    ck = tmp_path / "ck.pt"
    vae_training.train_vae(data, 16, moving.model_copy(update={"max_epochs": 4, "min_epochs": 4}), seed=1, init=init,
                  checkpoint=ck)
    resumed = vae_training.train_vae(data, 16, moving, seed=1, init=init, checkpoint=ck)
    assert [round(h["train_loss"], 4) for h in resumed.history] == [round(h["train_loss"], 4) for h in a.history]
    with pytest.raises(ValueError, match="warm start at epoch 5"):
        vae_training.train_vae(data, 16, more, seed=1, init=vae_training.WarmStart(init.weights, epoch=5, dm=0.0))


def test_stops_once_separated_after_min_epochs():
    img1, img2, is_action = tiny_pairs()
    cfg = TINY.model_copy(update={"max_epochs": 40, "min_epochs": 3})
    res = vae_training.train_vae(vae_training.PairTensors.from_arrays(img1, img2, is_action), 16, cfg, seed=0)
    assert res.stop_reason == "separated" and res.history[-1]["gap"] > 0
    assert 3 <= len(res.history) < 40


def test_split_and_gap():
    tr, va = vae_training.split_train_val(100, 0.15, 1122)
    assert len(va) == 15 and len(tr) == 85 and not set(tr) & set(va)
    assert vae_training._gap(torch.tensor([3.0, 4.0]), torch.tensor([1.0, 2.0]), 0) == 1.0
    assert math.isnan(vae_training._gap(torch.tensor([]), torch.tensor([1.0]), 0))


def test_an_epoch_is_a_fixed_number_of_steps_when_a_reference_size_is_set():
    from ace_tasks.vae_training import _epoch_order, steps_per_epoch

    one_pass = VAEConfig(steps_reference_pairs=None, batch_size=64)
    assert steps_per_epoch(1000, one_pass) == 15 and steps_per_epoch(10, one_pass) == 1
    fixed = VAEConfig(steps_reference_pairs=2500, batch_size=64, val_fraction=0.15)
    assert steps_per_epoch(1000, fixed) == steps_per_epoch(4000, fixed) == (2500 - 375) // 64
    # the steps of an epoch walk whole shuffled passes over the data
    order = _epoch_order(np.arange(10), 25, torch.Generator().manual_seed(0)).numpy()
    assert len(order) == 25
    assert sorted(order[:10]) == list(range(10)) and sorted(order[10:20]) == list(range(10))


def test_precision_selection_is_bf16_only_where_the_hardware_has_it(monkeypatch):
    from ace_tasks import compute

    assert compute.cpu_has_native_bf16("flags\t: fpu sse avx512f amx_bf16 amx_tile\n")
    assert compute.cpu_has_native_bf16("flags\t: fpu avx512f avx512_bf16\n")
    assert not compute.cpu_has_native_bf16("flags\t: fpu sse avx2 avx512f avx512bw\n")  # emulated bf16 only
    assert not compute.cpu_has_native_bf16("")
    assert compute.resolve_precision("fp32") == "fp32" and compute.resolve_precision("bf16") == "bf16"
    monkeypatch.setattr(compute, "cpu_has_native_bf16", lambda cpuinfo=None: False)
    assert compute.resolve_precision("auto", torch.device("cpu")) == "fp32"
    monkeypatch.setattr(compute, "cpu_has_native_bf16", lambda cpuinfo=None: True)
    assert compute.resolve_precision("auto", torch.device("cpu")) == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        compute.resolve_precision("fp16")
    with pytest.raises(ValueError, match="resolved precision"):
        compute.autocast("auto", torch.device("cpu"))


def test_bf16_training_is_deterministic_close_to_fp32_and_keeps_fp32_where_it_matters():
    img1, img2, is_action = tiny_pairs(n=24)
    data = vae_training.PairTensors.from_arrays(img1, img2, is_action)
    cfg = TINY.model_copy(update={"max_epochs": 4, "min_epochs": 4})
    a = vae_training.train_vae(data, 16, cfg, seed=2, precision="bf16")
    b = vae_training.train_vae(data, 16, cfg, seed=2, precision="bf16")
    f = vae_training.train_vae(data, 16, cfg, seed=2, precision="fp32")
    sa, sb, sf = (r.model.state_dict() for r in (a, b, f))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # the same seed, the same floats
    assert any(not torch.equal(sa[k], sf[k]) for k in sa)  # bf16 really ran
    assert all(v.dtype == torch.float32 and v.is_contiguous() for v in sa.values() if v.is_floating_point())
    assert a.history[-1]["train_loss"] == pytest.approx(f.history[-1]["train_loss"], rel=0.05)
    # the latents written downstream come from an fp32 forward pass
    z = vae.encode_images(a.model, img1)
    assert z.dtype == np.float32
    # under autocast the latent heads and the loss stay fp32
    x1, x2, act = data.batch(torch.arange(8), torch.device("cpu"), torch.channels_last)
    model = a.model.train().to(memory_format=torch.channels_last)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        recon, mu, logvar, zz = model(x1, torch.Generator().manual_seed(0))
    assert recon.dtype == torch.bfloat16 and mu.dtype == logvar.dtype == zz.dtype == torch.float32
    loss, _, d = vae_training.pair_loss(model, x1, x2, act, 1.0, 1.0, 1.0, 1.0, torch.Generator().manual_seed(0),
                                        "bf16")
    assert loss.dtype == torch.float32 and d.dtype == torch.float32


def test_fp32_channels_last_is_deterministic_and_the_same_computation_in_another_layout(monkeypatch):
    """``compute.channels_last`` changes the floats (oneDNN's kernels for that layout), not the
    training: the same seed gives the same weights, the first step agrees with the default
    layout's to float noise, and the model handed back is in the default layout."""
    img1, img2, is_action = tiny_pairs(n=24)
    data = vae_training.PairTensors.from_arrays(img1, img2, is_action)
    one = TINY.model_copy(update={"max_epochs": 1, "min_epochs": 1, "batch_size": 24})  # one step
    layouts = []  # the layout each training's batches and model were put in
    real = vae_training.memory_format
    monkeypatch.setattr(vae_training, "memory_format", lambda p, cl=False: layouts.append(real(p, cl)) or layouts[-1])
    a = vae_training.train_vae(data, 16, one, seed=2, channels_last=True)
    b = vae_training.train_vae(data, 16, one, seed=2, channels_last=True)
    f = vae_training.train_vae(data, 16, one, seed=2)
    assert layouts == [torch.channels_last, torch.channels_last, torch.contiguous_format]
    sa, sb, sf = (r.model.state_dict() for r in (a, b, f))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # the first step's loss (the same initial weights, in the other layout) agrees to float noise;
    # not the weights after it: Adam turns the noise in the zero gradient of a conv bias (before a
    # batch norm that cancels it) into a full step of +-lr
    assert a.history[0]["train_loss"] == pytest.approx(f.history[0]["train_loss"], rel=1e-5)
    assert all(v.is_contiguous() for v in sa.values() if v.is_floating_point())
    four = TINY.model_copy(update={"max_epochs": 4, "min_epochs": 4})
    cl, plain = (vae_training.train_vae(data, 16, four, seed=2, channels_last=c) for c in (True, False))
    assert cl.history[-1]["train_loss"] == pytest.approx(plain.history[-1]["train_loss"], rel=0.02)


# Recorded with the code before mixed precision existed (commit 496d9f4): fp32 must keep today's
# floats bit for bit. oneDNN picks its fp32 kernels by instruction set and the CPU's vendor, so the
# value is per (vendor, instruction set): the Intel Xeon's recorded then; the AMD EPYC's with AVX-512
# measured on 2026-12-20 with the code of 63a0073 (it differs in the 7th significant digit); on any
# other CPU the test says so instead of failing.
FP32_REFERENCE = {("GenuineIntel", "AVX512"): 8815.468359375, ("AuthenticAMD", "AVX512"): 8815.4685546875}


def _cpu_vendor() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("vendor_id")), "unknown")
    except OSError:
        return "unknown"


def test_fp32_gives_todays_numbers_bit_for_bit_on_the_smoke_profile():
    from configs.loader import load_config

    cpu = (_cpu_vendor(), torch.backends.cpu.get_cpu_capability())
    if cpu not in FP32_REFERENCE or torch.cuda.is_available():
        pytest.skip(f"references recorded on {sorted(FP32_REFERENCE)}, this is {cpu}")
    cfg = load_config("smoke")
    rng = np.random.default_rng(0)
    n, size = 96, cfg.sim.image_size
    img1 = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    img2 = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    act = np.arange(n) % 3 != 0
    vcfg = cfg.vae.model_copy(update={"max_epochs": 3, "min_epochs": 3})
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        data = vae_training.PairTensors.from_arrays(img1, img2, act)
        r = vae_training.train_vae(data, size, vcfg, seed=0, precision="fp32")
    finally:
        torch.set_num_threads(before)
    assert r.history[-1]["train_loss"] == FP32_REFERENCE[cpu]


def test_bf16_trainings_in_concurrent_threads_give_the_sequential_weights():
    """Two sweep cells train at once as threads of one process: bf16 must not make them interfere."""
    import threading

    from ace_tasks.compute import torch_threads

    img1, img2, is_action = tiny_pairs(n=24)
    data = vae_training.PairTensors.from_arrays(img1, img2, is_action)
    cfg = TINY.model_copy(update={"max_epochs": 3, "min_epochs": 3})

    def train(seed: int) -> dict:
        with torch_threads(1):
            return vae_training.train_vae(data, 16, cfg, seed=seed, precision="bf16").model.state_dict()

    alone = {seed: train(seed) for seed in (5, 6)}
    together: dict = {}
    threads = [threading.Thread(target=lambda s=seed: together.update({s: train(s)})) for seed in (5, 6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for seed in (5, 6):
        assert all(torch.equal(alone[seed][k], together[seed][k]) for k in alone[seed])


def test_progress_bars_carry_their_cell_s_name_and_end_at_100_percent_after_an_early_stop():
    import io

    from ace_tasks import progress

    out = io.StringIO()
    b = progress.bar(None, "MM", "table1/eps-lsr__T50__seed0", file=out, mininterval=0, total=10)
    for i in range(10):
        b.update(1)
        if i == 3:
            break
    progress.finish(b)
    text = out.getvalue()
    assert "table1/eps-lsr__T50__seed0 MM" in text and "100%" in text and "4/4" in text
    assert progress.bar(range(3), "MM", False).disable and progress.bar(range(3), "MM", True).desc == "MM"
