"""Config composition rules of trellis2.train: plugin names, `_target_` policy, debug presets, errors."""

from __future__ import annotations

import time

import pytest
from omegaconf import OmegaConf

from trellis2.train.config import CONFIG_DIR, ConfigError, compose_config, finalize_config
from trellis2.train.build import build
from trellis2.train.run import run, train
from spine_helpers import REPO_ROOT


def test_config_dir_is_the_repo_conf_tree():
    # trellis2/conf is what the package ships; in a checkout it resolves to the repo's conf/
    assert CONFIG_DIR.resolve() == (REPO_ROOT / "conf").resolve()
    assert (CONFIG_DIR / "train.yaml").is_file()


def test_experiment_selects_plugins_by_name(tmp_path):
    cfg = compose_config(["+experiment=toy"], output_dir=tmp_path)
    assert (cfg.data.name, cfg.model.name, cfg.system.name) == ("synthetic_vectors", "toy_mlp", "toy_regression")
    for key, spec in cfg.callbacks.items():
        assert ("name" in spec) != ("_target_" in spec), key
        if "_target_" in spec:
            assert spec._target_.startswith("lightning."), key
    assert cfg.trainer.max_steps == 300  # from the experiment, over trainer/default's 1e6


def test_command_line_wins_over_the_debug_preset(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast"], output_dir=tmp_path)
    assert cfg.trainer.max_steps == 2 and cfg.debug_preset == "fast"
    cfg = compose_config(["+experiment=toy", "debug=fast", "trainer.max_steps=5"], output_dir=tmp_path)
    assert cfg.trainer.max_steps == 5  # the command line is applied after every preset
    assert cfg.trainer.val_check_interval == 5 and cfg.callbacks.model_checkpoint.every_n_train_steps == 5
    assert cfg.trainer.accelerator == "cpu"  # the rest of the preset still applies


def test_experiment_debug_setup_applies_after_the_preset(tmp_path):
    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast"], output_dir=tmp_path)
    assert cfg.data.resolution == 32 and cfg.model.decoder.resolution == 32
    assert list(cfg.model.encoder.model_channels) == [8, 16, 32, 64, 128]  # from model_preset/*/tiny.yaml
    assert cfg.trainer.precision == "bf16-mixed"  # kept from the experiment
    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast", "data.resolution=64"], output_dir=tmp_path)
    assert cfg.model.decoder.resolution == 64


def test_debug_preset_does_not_revive_a_disabled_callback(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast", "callbacks.model_checkpoint=null"], output_dir=tmp_path)
    assert cfg.callbacks.model_checkpoint is None
    assert cfg.callbacks.throughput.log_every_n_steps == 1
    cfg = compose_config(["+experiment=toy", "debug=fast", "callbacks=none"], output_dir=tmp_path)
    assert not any(spec is not None for spec in (cfg.callbacks or {}).values())
    assert finalize_config(cfg) == cfg  # idempotent


def _cli(args, tmp_path, timeout=120, python_only=False):
    import subprocess
    import sys

    from spine_helpers import subprocess_env

    start = time.perf_counter()
    command = [sys.executable, *args] if python_only else [sys.executable, "-m", "trellis2.train", *args]
    proc = subprocess.run(command, cwd=tmp_path, env=subprocess_env(), capture_output=True, text=True,
                          timeout=timeout)
    return proc, time.perf_counter() - start


def test_cfg_job_shows_the_config_that_runs(tmp_path):
    proc, _ = _cli(["+experiment=toy", "debug=fast", "trainer.max_steps=5", "--cfg", "job"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    shown = OmegaConf.create(proc.stdout)
    assert shown.trainer.max_steps == 5 and shown.trainer.accelerator == "cpu" and shown.debug_preset == "fast"


@pytest.mark.parametrize(
    "override, expected",
    [
        ("trainer.max_step=5", ["trainer.max_step"]),
        ("+trainer.max_step=5", ["trainer", "max_step", "did you mean `trainer.max_steps`"]),
        ("+sparse_backend=triton", ["unknown top-level key `sparse_backend`", "sparse"]),
        ("sparse.backend=nope", ["sparse.backend=nope", "torch", "triton"]),
    ],
)
def test_config_errors_exit_2_before_any_work(override, expected, tmp_path):
    proc, elapsed = _cli(["+experiment=toy", "debug=fast", override], tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "configuration error" in proc.stderr
    for text in expected:
        assert text in proc.stderr, (text, proc.stderr[-2000:])
    assert not (tmp_path / "outputs").exists() or not list((tmp_path / "outputs").rglob("*.ckpt"))


@pytest.mark.parametrize("override", ["trainer.max_step=5", "+sparse_backend=triton"])
def test_a_typo_stops_before_torch_and_lightning_load(override, tmp_path):
    """The check runs before the training stack is imported: it costs Hydra's composition, not ~10 s of
    imports (``-X importtime`` lists every module the process loaded)."""
    proc, elapsed = _cli(["-X", "importtime", "-m", "trellis2.train", "+experiment=quickstart", override], tmp_path,
                         python_only=True)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    loaded = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in loaded if m.split(".")[0] in ("torch", "lightning", "numpy"))
    assert not heavy, heavy[:10]
    print(f"\n{override}: status 2 in {elapsed:.2f} s, {len(loaded)} modules loaded")


@pytest.mark.parametrize("flags", [["--help"], ["+experiment=toy", "--cfg", "job"]])
def test_help_and_the_shown_config_need_no_torch(flags, tmp_path):
    proc, elapsed = _cli(["-X", "importtime", "-m", "trellis2.train", *flags], tmp_path, python_only=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "trainer" in proc.stdout  # Hydra's help lists the config groups; --cfg job shows the config
    loaded = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in loaded if m.split(".")[0] in ("torch", "lightning", "numpy"))
    assert not heavy, heavy[:10]
    print(f"\n{' '.join(flags)}: {elapsed:.2f} s, {len(loaded)} modules loaded")


def test_ctrl_c_during_start_up_exits_130_without_a_traceback(tmp_path):
    """SIGINT about a second after the start (Hydra composing, torch loading): status 130, one line, no
    traceback (a KeyboardInterrupt inside a half-done import would leave broken modules behind)."""
    import signal
    import subprocess
    import sys

    from spine_helpers import subprocess_env

    proc = subprocess.Popen([sys.executable, "-m", "trellis2.train", "+experiment=toy", "debug=fast"], cwd=tmp_path,
                            env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert "Traceback" not in err and "trellis2.train: interrupted" in err, err[-2000:]


def test_missing_data_path_is_a_config_error_naming_the_key(tmp_path):
    cfg = compose_config(["+experiment=scvae_stage1", f"data.path={tmp_path}/nowhere"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"data.path=.*nowhere: no such directory.*trellis2.data.prepare"):
        build(cfg)
    (tmp_path / "empty").mkdir()
    cfg = compose_config(["+experiment=scvae_stage1", f"data.path={tmp_path}/empty"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match="not a prepared dataset"):
        build(cfg)


def test_missing_lpips_weights_name_the_config_key(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.delenv("TRELLIS2_LPIPS_VGG", raising=False)
    cfg = compose_config(["+experiment=scvae_stage2", "debug=fast", "system.render.lpips_pretrained=true"],
                         output_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"system.render.lpips_pretrained=false.*") as info:
        build(cfg)
    assert "vgg16" in str(info.value) and "system.render.lpips_path" in str(info.value)


def test_sparse_backend_is_recorded_and_reaches_the_layers(tmp_path, monkeypatch):
    from trellis2.sparse.nn import SubMConv3d
    from trellis2.train.build import resolve_backends

    monkeypatch.delenv("TRELLIS2_SPARSE_BACKEND", raising=False)
    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast"], output_dir=tmp_path)
    assert resolve_backends(cfg).sparse.backend == "torch"
    monkeypatch.setenv("TRELLIS2_SPARSE_BACKEND", "triton")  # the environment is the fallback only
    assert resolve_backends(cfg).sparse.backend == "triton"
    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast", "sparse.backend=torch",
                          "+sparse.per_model.decoder=triton"], output_dir=tmp_path)
    parts = build(cfg)
    system = parts["system"]
    assert {m.backend for m in system.encoder.modules() if isinstance(m, SubMConv3d)} == {"torch"}
    assert {m.backend for m in system.decoder.modules() if isinstance(m, SubMConv3d)} == {"triton"}
    with pytest.raises(ConfigError, match="sparse.per_model.nope: this run has no model"):
        build(compose_config(["+experiment=scvae_stage1", "debug=fast", "+sparse.per_model.nope=torch"], output_dir=tmp_path))


@pytest.mark.parametrize(
    "override, expected",
    [
        ("system.name=nope", ["unknown system 'nope'", "toy_regression"]),
        ("data.name=nope", ["unknown datamodule 'nope'", "synthetic_vectors"]),
        ("model.name=nope", ["unknown model 'nope'", "toy_mlp"]),
        ("callbacks.ema.name=nope", ["unknown callback 'nope'", "adaptive_grad_clip", "ema"]),
    ],
)
def test_unknown_plugin_is_a_config_error_listing_known_names(override, expected, tmp_path, capsys):
    cfg = compose_config(["+experiment=toy", "debug=fast", override], output_dir=tmp_path)
    assert run(cfg) == 2
    err = capsys.readouterr().err
    assert "configuration error" in err
    for text in expected:
        assert text in err
    assert not (tmp_path / "checkpoints").exists()  # rejected before anything was built or written


def test_unexpected_plugin_argument_names_the_accepted_ones(tmp_path):
    cfg = compose_config(["+experiment=toy", "+data.bogus=1"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match="bogus.*accepts"):
        build(cfg)


def test_target_is_reserved_for_lightning_objects(tmp_path):
    cfg = compose_config(["+experiment=toy", "+callbacks.mine._target_=my_package.MyCallback"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match="only for Lightning's own objects"):
        build(cfg)


def test_double_clipping_is_refused(tmp_path):
    cfg = compose_config(["+experiment=toy", "trainer.gradient_clip_val=1.0"], output_dir=tmp_path)
    with pytest.raises(ConfigError, match="clip twice"):
        build(cfg)


def test_output_dir_must_be_known_outside_hydra():
    cfg = compose_config(["+experiment=toy"])
    with pytest.raises(ConfigError, match="paths.output_dir"):
        build(cfg)


def test_ckpt_path_must_exist(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast", f"ckpt_path={tmp_path}/missing.ckpt"], output_dir=tmp_path)
    assert run(cfg) == 2


def test_composition_errors_name_the_options(tmp_path, capsys):
    assert run(compose_config([], output_dir=tmp_path)) == 2  # no experiment: data/model/system unset
    assert "+experiment=NAME" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="toy"):
        compose_config(["+experiment=no_such_experiment"])  # Hydra lists the available experiments


def test_resolved_config_is_saved_next_to_the_checkpoints(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast"], output_dir=tmp_path)
    assert run(cfg) == 0
    saved = OmegaConf.load(tmp_path / "config.yaml")
    assert saved.trainer.max_steps == 2 and saved.model.in_dim == 8  # interpolations resolved
    assert saved.paths.checkpoint_dir == str(tmp_path / "checkpoints")
    assert (tmp_path / "checkpoints").is_dir()


def test_overfit_preset_repeats_one_batch_and_fits_it(tmp_path):
    import csv

    cfg = compose_config(["+experiment=toy", "debug=overfit", "trainer.max_steps=20",
                          "trainer.log_every_n_steps=1", "trainer.enable_progress_bar=false"], output_dir=tmp_path)
    assert train(cfg)["global_step"] == 20
    rows = list(csv.DictReader(open(tmp_path / "csv" / "version_0" / "metrics.csv")))
    losses = [float(r["train/loss"]) for r in rows if r.get("train/loss")]
    assert len(losses) == 20 and losses[-1] < 0.1 * losses[0]


def test_profile_preset_writes_a_report(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=profile", "trainer.max_steps=5",
                          "trainer.enable_progress_bar=false"], output_dir=tmp_path)
    train(cfg)
    assert "run_training_batch" in (tmp_path / "fit-profile.txt").read_text()


@pytest.mark.parametrize("model", ["scvae_shape", "scvae_shape_tiny", "scvae_material", "scvae_material_tiny", "toy_mlp"])
def test_model_configs_compose_on_their_own(model, tmp_path):
    cfg = compose_config([f"model={model}"], output_dir=tmp_path)
    plain = OmegaConf.to_container(cfg.model, resolve=True)  # no interpolation into data.* or elsewhere
    assert plain


def test_a_preset_that_replaces_the_data_says_so_on_the_console(tmp_path, capsys):
    from trellis2.train.run import _announce_debug_data

    _announce_debug_data(compose_config(["+experiment=scvae_stage1", "debug=fast"], output_dir=tmp_path))
    err = capsys.readouterr().err
    assert "debug=fast: training on 4 synthetic assets at 32³" in err and "synthetic_fast_32" in err
    _announce_debug_data(compose_config(["+experiment=scvae_stage1", "debug=fast", f"data.path={tmp_path}",
                                         "data.synthetic=null"], output_dir=tmp_path))
    assert capsys.readouterr().err == ""  # the user's data: nothing replaced
