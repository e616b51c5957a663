import pytest

from configs.loader import CONFIG_DIR, ConfigError, available_profiles, is_sweep, load_config, load_sweep, read_profile
from configs.schema import ExperimentConfig


def test_profiles_load():
    assert {"default", "smoke"} <= set(available_profiles())
    default = load_config("default")
    smoke = load_config("smoke")
    assert default.dataset.n_pairs == 2500 and default.dataset.n_holdout == 2500
    assert smoke.sim.image_size == 32 and smoke.dataset.n_pairs < 100


def test_defaults_are_written_once_in_the_schema():
    assert read_profile(CONFIG_DIR / "default.yaml") == {"name": "default"}
    assert load_config("default") == ExperimentConfig()


@pytest.mark.parametrize("name", [p for p in available_profiles() if p != "paper_results"])
def test_every_shipped_profile_and_sweep_validates(name):
    if is_sweep(name):
        sweep, cells = load_sweep(name)
        assert cells and len(cells) == len(sweep.frameworks) * len(sweep.ratios) * len(sweep.seeds)
    else:
        assert load_config(name).name == name


def _repeats(raw: dict, inherited: dict, path: str = "") -> list[str]:
    """Keys of a profile that only repeat what it inherits."""
    out = []
    for key, value in raw.items():
        if key in ("extends", "name"):
            continue
        base = inherited.get(key)
        if isinstance(value, dict) and isinstance(base, dict):
            out += _repeats(value, base, f"{path}{key}.")
        elif _same(value, base):
            out.append(path + key)
    return out


def _same(a, b) -> bool:
    norm = lambda v: [norm(x) for x in v] if isinstance(v, (list, tuple)) else v  # noqa: E731
    return norm(a) == norm(b)


@pytest.mark.parametrize("name", [p for p in available_profiles() if p != "paper_results" and not is_sweep(p)])
def test_profiles_list_only_what_differs_from_what_they_extend(name):
    raw = read_profile(CONFIG_DIR / f"{name}.yaml")
    parent = load_config(raw["extends"]).model_dump(mode="json") if "extends" in raw else \
        ExperimentConfig().model_dump(mode="json")
    assert _repeats(raw, parent) == []


def test_extends_inherits_what_a_profile_does_not_list(tmp_path):
    (tmp_path / "base.yaml").write_text("extends: smoke\nname: base\nsim: {jitter: 0.1}\nvae: {max_epochs: 3}\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nname: child\nvae: {max_epochs: 4}\n")
    smoke, base, child = load_config("smoke"), load_config(tmp_path / "base.yaml"), load_config(tmp_path / "child.yaml")
    assert ExperimentConfig().sim.jitter == 0.17 and smoke.sim.jitter == 0.17  # the schema's, through default
    assert base.sim.jitter == child.sim.jitter == 0.1  # from base, two levels up
    assert child.vae.max_epochs == 4 and base.vae.max_epochs == 3  # the nearest file wins
    assert child.vae.base_channels == smoke.vae.base_channels == 8  # merged per key, not per section
    assert child.sim.image_size == 32 and child.name == "child"


def test_overrides():
    cfg = load_config("smoke", ["sim.image_size=16", "dataset.ratios=[1.0, 0.5, 0.3]", "ratio=0.3"])
    assert cfg.sim.image_size == 16 and cfg.dataset.ratios == (1.0, 0.5, 0.3) and cfg.ratio == 0.3
    # the dataset alone can be any size; the MM needs a power of two
    assert load_config("smoke", ["framework=dataset", "sim.image_size=40"]).sim.image_size == 40


@pytest.mark.parametrize(
    "override, message",
    [
        ("dataset.n_pairs=-3", "dataset.n_pairs: Input should be greater than or equal to 2"),
        ("dataset.colour=1", "dataset.colour: unknown key"),
        ("sim.brightness=[2, 1]", "sim.brightness: Value error, range must be (low, high)"),
        ("sim.image_size=big", "sim.image_size: Input should be a valid integer"),
        ("dataset.ratios=[0.5, 1.5]", "dataset.ratios"),
        ("nonsense", "must look like section.key=value"),
        ("sim.image_size=40", "sim.image_size: the MM needs a power of two >= 16, got 40"),
        ("ratio=0.25", "ratio: 0.25 is not one of dataset.ratios"),
        ("framework=magic", "framework: Input should be 'dataset', 'eps-lsr', 'ab-lsr', 'a-lsr', 'c-lsr', "
                            "'eb-lsr', 'e-lsr' or 'ace-lsr'"),
    ],
)
def test_broken_config_names_the_key(override, message):
    with pytest.raises(ConfigError) as err:
        load_config("smoke", [override])
    assert message in str(err.value)


def test_broken_files(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text(f"extends: {tmp_path / 'a.yaml'}\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("sim: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("- a list\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(tmp_path / "d.yaml")
    with pytest.raises(ConfigError, match="profiles: "):
        load_config("no-such-profile")


def test_too_few_pairs_for_the_smallest_ratio():
    with pytest.raises(ConfigError, match="fewer than 2 pairs"):
        load_config("smoke", ["dataset.n_pairs=4", "dataset.ratios=[1.0, 0.3]"])


def test_a_name_that_is_both_a_profile_and_a_sweep_is_refused(tmp_path, monkeypatch):
    from configs import loader

    (tmp_path / "experiments").mkdir()
    (tmp_path / "twin.yaml").write_text("extends: default\nname: twin\n")
    (tmp_path / "experiments" / "twin.yaml").write_text("sweep: {name: twin, frameworks: [eps-lsr], ratios: [0.5], "
                                                        "seeds: [0]}\n")
    monkeypatch.setattr(loader, "CONFIG_DIR", tmp_path)
    with pytest.raises(ConfigError, match=r"'twin' names more than one config \(configs/twin.yaml, "
                                          r"configs/experiments/twin.yaml\)"):
        loader.resolve_profile("twin")
    assert loader.resolve_profile("experiments/twin") == tmp_path / "experiments" / "twin.yaml"


def test_a_sweep_in_a_subfolder_is_found_by_its_bare_name_unless_two_share_it(tmp_path, monkeypatch):
    """paper/ and studies/ sweeps answer to their bare name (and to experiments/NAME, as the studies'
    recorded commands wrote them before the move); a name two subfolders share is refused."""
    from configs import loader

    for folder in ("studies", "paper"):
        (tmp_path / "experiments" / folder).mkdir(parents=True)
    (tmp_path / "experiments" / "studies" / "budget.yaml").write_text("sweep: {name: budget}\n")
    monkeypatch.setattr(loader, "CONFIG_DIR", tmp_path)
    found = tmp_path / "experiments" / "studies" / "budget.yaml"
    assert loader.resolve_profile("budget") == loader.resolve_profile("experiments/budget") == found
    assert loader.resolve_profile("experiments/studies/budget") == loader.resolve_profile("studies/budget") == found
    assert loader.resolve_profile("budget.yaml") == loader.resolve_profile("experiments/budget.yaml") == found
    with pytest.raises(ConfigError, match="no config file or profile named 'budge[?]'"):
        loader.resolve_profile("budge?")  # a name, not a pattern
    (tmp_path / "experiments" / "paper" / "budget.yaml").write_text("sweep: {name: budget}\n")
    with pytest.raises(ConfigError, match="'budget' names more than one config .configs/experiments/paper/budget.yaml, "
                                          "configs/experiments/studies/budget.yaml."):
        loader.resolve_profile("budget")
    (tmp_path / "budget.yaml").write_text("extends: default\n")  # a profile of the same name: also ambiguous
    with pytest.raises(ConfigError, match="'budget' names more than one config .configs/budget.yaml, "):
        loader.resolve_profile("budget")
    with pytest.raises(ConfigError, match="no config file or profile named 'nothing'"):
        loader.resolve_profile("nothing")


def test_the_shipped_sweeps_names_are_unique_and_none_is_a_profile_s():
    """Every sweep answers to its bare name: no two share a file name or a sweep name, and none a profile's."""
    files = sorted((CONFIG_DIR / "experiments").rglob("*.yaml"))
    stems = [p.stem for p in files]
    assert len(stems) == len(set(stems)) and not set(stems) & {p.stem for p in CONFIG_DIR.glob("*.yaml")}
    names = [load_sweep(str(p))[0].name for p in files]
    assert len(names) == len(set(names))
    assert {p.parent.name for p in files} == {"experiments", "paper", "studies"}


PINNED = ("compute.precision", "dataset.seed", "ace.update.mm", "ace.update.mm_epochs", "execution.replan")


def test_the_headline_sweeps_pin_what_matters_and_today_s_defaults():
    """configs/experiments/paper/: each sweep pins precision, data seed and the MM update (a later
    default change leaves the headline alone), and table1_v2's cells are today's default profile's
    own cells: a default change makes this fail, so whoever makes it decides whether the headline
    is measured again (then the pins follow) or keeps its pins (then this test says so)."""
    files = sorted((CONFIG_DIR / "experiments" / "paper").glob("*.yaml"))
    assert {p.stem for p in files} == {"table1_v2", "table1_epsilon", "ratio", "table1_data_seed4",
                                       "table1_data_seed5", "folding_f50"}
    for path in files:
        sweep, cells = load_sweep(str(path))
        pinned = {o.split("=")[0] for o in sweep.overrides}
        assert set(PINNED) <= pinned, (path.name, set(PINNED) - pinned)
        assert all(c.compute.precision == "fp32" for c in cells)
    _, cells = load_sweep("paper/table1_v2")
    _, plain = load_sweep("table1_5seeds", ["compute.precision=fp32"])
    assert [c.model_dump() for c in cells] == [c.model_dump() for c in plain]
    _, seed4 = load_sweep("paper/table1_data_seed4")
    assert {c.dataset.seed for c in seed4} == {4} and {c.framework for c in seed4} == {"eps-lsr", "ace-lsr"}


def test_the_folding_profile_is_the_paper_s_folding_setting():
    cfg = load_config("tshirt", ["framework=ace-lsr"])
    assert cfg.task.name == "folding" and cfg.dataset.n_pairs == 1150 and cfg.roadmap.directed
    assert cfg.ace.lpm.reliability_factor == 1.5 and cfg.ace.sm.epochs == 200 and cfg.ace.explore.n_steps == 20
    assert cfg.ace.sm.group_by == "pick"
