import subprocess
import sys
import time

import numpy as np

from ops.cli import main


def test_help_is_fast_and_light():
    code = (
        "import sys, contextlib, io\n"
        "from ops.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try: main(['--help'])\n"
        "    except SystemExit: pass\n"
        "heavy = [m for m in ('prefect', 'mlflow', 'torch', 'pymunk') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    started = time.time()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert time.time() - started < 10


def test_dataset_export(tmp_path, capsys):
    args = ["dataset", "smoke", "--set", "dataset.n_pairs=12", "--set", "dataset.n_holdout=5"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    with np.load(tmp_path / "a" / "train.npz") as d:
        fields = {"img1", "img2", "is_action", "action", "action_id", "state1", "state2", "grid1", "grid2"}
        assert set(d.files) >= fields
        assert d["img1"].shape == (12, 32, 32, 3) and d["img1"].dtype == np.uint8
        assert d["action"].shape == (12, 4) and d["grid1"].shape == (12, 3, 3)
    with np.load(tmp_path / "a" / "holdout.npz") as d:
        assert set(d.files) >= {"images", "states", "grids"} and d["images"].shape == (5, 32, 32, 3)
    for name in ("train.npz", "holdout.npz", "subsamples.npz", "card.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "sample_pairs.png").stat().st_size > 1000


def test_broken_config_fails_before_work(tmp_path, capsys):
    assert main(["run", "smoke", "--set", "dataset.n_holdout=0"]) == 2
    err = capsys.readouterr().err
    assert "dataset.n_holdout: Input should be greater than or equal to 2" in err
    assert main(["dataset", "missing-profile", "--out", str(tmp_path)]) == 2
    assert "no config file or profile named 'missing-profile'" in capsys.readouterr().err
