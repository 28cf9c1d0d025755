"""Issue 14's catalogue of bad inputs: each CLI case exits with code 2 and one line `error: ...`
naming the key or file, prints no traceback, and leaves every file that was there before (a prior
run folder, reports, checkpoints) exactly as it was, with nothing new beside it. The CLIs run
in-process and every case fails before anything is built or compiled; the Python API cases
check NaN and out-of-range values raise ValueError naming the field."""
import hashlib
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import eval as eval_cli
import train
from configs.tiny import get_config
from conftest import damage_checkpoint
from envs import episodes, render
from envs.scene import Primitive, Room, Scene, pack_scene
from psljax import checkpoint, config_check, goal_store, run_log, training
from psljax import support_bank as sb


def snapshot(root) -> dict:
    """{path: sha256} of every file and folder under root."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        out.update({os.path.join(dirpath, d): "dir" for d in dirnames})
        for f in filenames:
            with open(os.path.join(dirpath, f), "rb") as fh:
                out[os.path.join(dirpath, f)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def run_cli(main, argv, capsys, root, match: str):
    """main(argv) must exit 2 with one stderr line `error: ...` matching `match`, and change nothing under root."""
    before = snapshot(root)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert exit_info.value.code == 2, captured.err
    assert "Traceback" not in captured.err + captured.out
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert match in lines[0], lines[0]
    assert snapshot(root) == before
    return lines[0]


def save_state(run, steps=(1, 2), config=None):
    """A run folder: config.json and small orbax checkpoints `steps` in train.py's layout."""
    config_json = (config or get_config()).to_json(indent=1)
    mngr = checkpoint.manager(str(run), keep=10)
    for step in steps:
        checkpoint.save(mngr, step, {"learner": {"params": {"w": np.full((3,), step, np.float32)}}}, config_json)
    (run / "config.json").write_text(config_json)


@pytest.fixture
def root(tmp_path):
    """tmp_path holding a prior run (runs/prior: config.json, metrics, checkpoints 1 and 2, an eval report)."""
    prior = tmp_path / "runs" / "prior"
    prior.mkdir(parents=True)
    save_state(prior)
    (prior / "metrics.csv").write_text("env_steps,loss\n128,0.5\n")
    (prior / "eval").mkdir()
    (prior / "eval" / "imagenav-image.json").write_text('{"old": "report"}')
    (prior / "eval" / "imagenav-image.episodes.jsonl").write_text('{"episode_id": "0"}\n')
    return tmp_path


def write(path, text):
    path.write_text(text)
    return str(path)


TRAIN_OVERRIDES = [
    ("log.keep_checkpoints=0", "log.keep_checkpoints = 0: must be an integer >= 1"),
    ("log.checkpoint_every=0", "log.checkpoint_every = 0"),
    ("ppo.lr=-0.001", "ppo.lr = -0.001: must be a finite number > 0"),
    ("ppo.lr=0", "ppo.lr = 0.0"),
    ("ppo.gamma=1.5", "ppo.gamma = 1.5: must be a finite number in (0, 1]"),
    ("ppo.gae_lambda=-0.1", "ppo.gae_lambda"),
    ("ppo.clip_eps=0", "ppo.clip_eps"),
    ("ppo.entropy_coef=-1", "ppo.entropy_coef"),
    ("ppo.value_coef=-0.5", "ppo.value_coef"),
    ("ppo.adam_eps=0", "ppo.adam_eps"),
    ("ppo.weight_decay=-1e-6", "ppo.weight_decay"),
    ("ppo.max_grad_norm=0", "ppo.max_grad_norm"),
    ("ppo.num_envs=0", "ppo.num_envs = 0"),
    ("ppo.num_minibatches=3", "ppo.num_minibatches = 3 does not divide"),
    ("augment.jitter=2", "augment.jitter"),
    ("augment.pad=-1", "augment.pad"),
    ("support_bank.threshold=1.5", "support_bank.threshold"),
    ("support_bank.capacity=0", "support_bank.capacity"),
    ("env.image_size=0", "env.image_size = 0"),
    ("env.max_steps=0", "env.max_steps = 0"),
    ("env.reward_type=euclid", "env.reward_type = 'euclid'"),
    ("env.angle_reward=atg", "env.angle_reward = 'atg'"),
    ("ppo.truncation=value", "ppo.truncation = 'value'"),
    ("agent.encoder_pool=max", "agent.encoder_pool = 'max'"),
    ("agent.goal_fusion=mid", "agent.goal_fusion = 'mid'"),
    ("agent.goal_fusion=early", "reads the goal image; set --config.env.goal_rgb=true"),
    ("agent.spm_product=2", "--config.agent.spm_product=2: ('Non-boolean argument to boolean flag'"),
    ("env.houses=train:0", "env.houses = 'train:0'"),
    ("env.houses=attic:2", "env.houses = 'attic:2'"),
    ("env.houses=val:100000:1", "env.houses = 'val:100000:1': house_seeds"),
    ("env.hfov_deg=180", "env.hfov_deg = 180.0"),
    ("env.num_rooms=1", "env.num_rooms = 1"),
    ("env.num_goals=0", "env.num_goals = 0"),
    ("env.success_distance=0", "env.success_distance = 0.0"),
    ("env.curriculum_houses=1", "env.curriculum_houses = 1: must be below the 1 houses of env.houses = 'train:1'"),
    ("env.curriculum_goals=8 env.curriculum_steps=512", "env.curriculum_goals = 8: must be below env.num_goals = 8"),
    ("env.curriculum_goals=4", "env.curriculum_goals = 4: must be below env.num_goals = 8, with env.curriculum_steps > 0"),
    ("env.curriculum_max_geodesic=2", "env.curriculum_max_geodesic = 2.0: must lie between env.min_geodesic"),
    ("ppo.lr_decay_from=512", "ppo.lr_decay_from = 512: a linear decay's start, so it needs ppo.lr_decay = 'linear'"),
    ("env.max_geodesic=0.5", "env.max_geodesic = 0.5: must be > env.min_geodesic"),
    ("store.num_keep=1000", "store.num_keep = 1000"),
    ("store.pitches_deg=(100,)", "store.pitches_deg = (100,)"),
    ("store.pitches_deg=()", "store.pitches_deg = ()"),
    ("store.image_size=4", "store.image_size = 4"),
    ("store.temperature=-1", "store.temperature = -1.0"),
    ("store.zson_views=true store.gvs=false", "store.zson_views = True: needs store.gvs = True (it is False)"),
    ("store.zson_views=true store.num_yaws=6", "store.num_yaws = 6 a multiple of 4"),
    ("agent.encoder_groups=0", "agent.encoder_groups = 0"),
    ("agent.core=rnn", "agent.core = 'rnn'"),
    ("agent.num_actions=5", "agent.num_actions = 5"),
    ("clip.dtype=float64", "clip.dtype = 'float64'"),
    ("total_steps=0", "total_steps = 0"),
    ("name=a/b", "name = 'a/b'"),
    ("ppo.lrr=1", "unknown config key 'ppo.lrr'"),
    ("ppo.lr=fast", "--config.ppo.lr=fast: could not convert string to float"),
    ("ppo.num_envs=1.5", "--config.ppo.num_envs=1.5: invalid literal for int"),
]


@pytest.mark.parametrize("override,match", TRAIN_OVERRIDES, ids=[o for o, _ in TRAIN_OVERRIDES])
def test_train_refuses_bad_values_before_building(root, capsys, override, match):
    workdir = str(root / "runs")
    flags = [f"--config.{o}" for o in override.split()]  # an entry may set several keys
    run_cli(train.main, ["--config=configs/tiny.py", *flags, f"--workdir={workdir}",
                         "--cache-dir=/nonexistent/never-built", "--no-progress"], capsys, root, match)


def test_offline_clip_weights_are_one_line(root, capsys):
    """open_clip weights that cannot be fetched (conftest sets HF_HUB_OFFLINE=1): one line saying
    how to supply them, before any house is built."""
    workdir = str(root / "runs")
    run_cli(train.main, ["--config=configs/tiny.py", "--config.clip.name=RN50", "--config.clip.pretrained=openai",
                         f"--workdir={workdir}", "--cache-dir=/nonexistent/never-built", "--no-progress"], capsys,
            root, "CLIP weights RN50/openai could not be fetched")


CONFIG_FILES = {
    "no_get_config.py": ("c = 1\n", "defines no get_config()"),
    "syntax.py": ("def get_config(:\n", "syntax.py line 1"),
    "not_a_config.py": ("def get_config():\n    return {'a': 1}\n", "returned a dict"),
    "typo.py": ("from configs.tiny import get_config as tiny\n\ndef get_config():\n    c = tiny()\n"
                "    c.ppo.lrr = 1.0\n    return c\n", "unknown config key 'ppo.lrr'"),
    "zero_size.py": ("from configs.tiny import get_config as tiny\n\ndef get_config():\n    c = tiny()\n"
                     "    c.env.image_size = 0\n    return c\n", "env.image_size = 0: must be an integer >= 1"),
    "needs_variant.py": ("def get_config(row):\n    return None\n", "needs a variant"),
    "wrong_type.py": ("from configs.tiny import get_config as tiny\n\ndef get_config():\n    c = tiny()\n"
                      "    c.total_steps = 'many'\n    return c\n", "get_config() of"),
}


@pytest.mark.parametrize("name", sorted(CONFIG_FILES))
def test_train_refuses_bad_config_files(root, capsys, name):
    text, match = CONFIG_FILES[name]
    path = write(root / name, text)
    run_cli(train.main, [f"--config={path}", f"--workdir={root / 'runs'}"], capsys, root, match)


@pytest.mark.parametrize("argv,match", [
    (["--config=configs/nothing.py"], "no such file 'configs/nothing.py'"),
    (["--config=configs/tiny.py:big"], "has no variants"),
    (["--config=configs/psl.py:nope"], "unknown ablation row 'nope'"),
    (["--config=configs/tiny.py", "--name=a/b"], "--name 'a/b'"),
    (["--resume", "{prior}", "--config=configs/tiny.py"], "drop --config"),
    (["--resume", "{prior}", "--name=other"], "drop --name"),
    (["--resume", "{prior}", "--workdir=elsewhere"], "drop --workdir"),
    (["--resume", "{root}/runs/none"], "no config.json"),
    (["--resume", "{bad_json}"], "config.json is not JSON"),
    (["--resume", "{prior}", "--config.log.keep_checkpoints=0"], "log.keep_checkpoints = 0"),
    (["--resume", "{prior}", "--config.ppo.num_envs=16"], "ppo.num_envs: 8 (checkpoint) vs 16 (now)"),
])
def test_train_refuses_bad_arguments(root, capsys, argv, match):
    bad_json = root / "runs" / "bad_json"
    bad_json.mkdir()
    (bad_json / "config.json").write_text('{"name": "tiny", ')
    fill = dict(prior=root / "runs" / "prior", root=root, bad_json=bad_json)
    argv = [a.format(**fill) for a in argv] + ["--cache-dir=/nonexistent/never-built"]
    if "--resume" not in argv:
        argv.append(f"--workdir={root / 'runs'}")
    run_cli(train.main, argv, capsys, root, match)


def test_train_refuses_a_folder_that_holds_a_run_before_building(root, capsys):
    before = snapshot(root)
    with pytest.raises(FileExistsError, match="prior already exists and is not empty"):
        training.train(get_config(), str(root / "runs" / "prior"), cache_dir="/nonexistent/never-built")
    assert snapshot(root) == before


def test_unwritable_workdir_is_one_line(root, capsys):
    target = "/sys/psljax-read-only"
    try:
        os.mkdir(target)
        os.rmdir(target)
        pytest.skip("/sys is writable here")
    except OSError:
        pass
    run_cli(train.main, ["--config=configs/tiny.py", f"--workdir={target}", "--cache-dir=/nonexistent/never-built"],
            capsys, root, target)


def test_run_folders_are_claimed_exclusively(tmp_path):
    """Two runs of one name in the same second: the second gets run-2 (CLI) or an error (API); a
    claimed folder's config.json is the first run's."""
    base = str(tmp_path / "tiny-20260101-120000")
    assert run_log.claim_run_dir(base, '{"run": 1}', unique=True) == base
    assert run_log.claim_run_dir(base, '{"run": 2}', unique=True) == base + "-2"
    with pytest.raises(FileExistsError, match="already exists and is not empty"):
        run_log.claim_run_dir(base, '{"run": 3}')
    assert json.load(open(os.path.join(base, "config.json"))) == {"run": 1}
    assert json.load(open(base + "-2/config.json")) == {"run": 2}
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_log.claim_run_dir(str(empty), "{}") == str(empty)


EVAL_ARGS = [
    (["--num-envs", "0"], "--num-envs 0: must be an integer >= 1"),
    (["--videos", "-1"], "--videos -1"),
    (["--max-steps", "0"], "--max-steps 0"),
    (["--seeds", "0"], "--seeds 0"),
    (["--goal-mode", "text"], "--goal-mode text: task imagenav has an image goal"),
    (["--checkpoint", "7"], "--checkpoint 7: not among the run's checkpoints [1, 2]"),
    (["--checkpoint", "soon"], "--checkpoint 'soon'"),
    (["--checkpoint", "best"], "run the sweep first"),
    (["--all-checkpoints", "--num-envs", "0"], "--num-envs 0"),
    (["--all-checkpoints", "--goal-mode", "sei"], "--goal-mode sei"),
    (["--all-checkpoints", "--checkpoint", "2"], "drop --checkpoint"),
    (["--all-checkpoints", "--videos", "2"], "drop --videos"),
    (["--all-checkpoints", "--split", "train"], "drop --split train"),
    (["--split", "train", "--episodes", "mine.json.gz"], "--split train picks the generated episodes"),
    (["--support-bank", "bank.npz"], "--support-bank: goal mode image of task imagenav reads no support bank"),
    (["--all-checkpoints", "--support-bank", "bank.npz"], "drop --support-bank"),
    (["--tag", "a/b"], "--tag 'a/b'"),
    (["--all-checkpoints", "--tag", "unseen"], "drop --tag"),
]


@pytest.mark.parametrize("extra,match", EVAL_ARGS, ids=[" ".join(a) for a, _ in EVAL_ARGS])
def test_eval_refuses_bad_arguments_before_touching_reports(root, capsys, extra, match):
    run_cli(eval_cli.main, ["--run", str(root / "runs" / "prior"), "--task", "imagenav", "--no-progress"] + extra,
            capsys, root, match)


def test_eval_names_a_run_that_is_not_one(root, capsys):
    run_cli(eval_cli.main, ["--run", str(root / "runs" / "none"), "--task", "imagenav"], capsys, root, "no config.json")
    bad = root / "runs" / "prior" / "config.json"
    bad.write_text("{oops")
    run_cli(eval_cli.main, ["--run", str(root / "runs" / "prior"), "--task", "imagenav"], capsys, root,
            "config.json is not JSON")


def test_unwritable_eval_folder_is_one_line_before_loading(root, capsys):
    """RUN/eval that cannot take a file (here a plain file where the folder should be; root can
    write to any read-only folder) fails in one line naming it, before the policy is loaded."""
    run = root / "runs" / "other"
    run.mkdir()
    save_state(run)
    (run / "eval").write_text("not a folder")
    run_cli(eval_cli.main, ["--run", str(run), "--task", "imagenav"], capsys, root, str(run / "eval"))


def test_a_damaged_checkpoint_is_one_line_naming_the_step(root, capsys):
    prior = root / "runs" / "prior"
    damage_checkpoint(prior, 2, "meta")
    line = run_cli(eval_cli.main, ["--run", str(prior), "--task", "imagenav"], capsys, root, "checkpoint 2 (")
    assert "is damaged" in line and "--checkpoint 1" in line


def test_restore_of_damaged_state_names_the_step_and_the_way_on(root):
    prior = root / "runs" / "prior"
    damage_checkpoint(prior, 2, "state")
    abstract = {"learner": {"params": {"w": jax_struct((3,))}}}
    mngr = checkpoint.manager(str(prior), 10)
    with pytest.raises(checkpoint.DamagedCheckpoint, match=r"checkpoint 2 .* is damaged .*--checkpoint 1"):
        checkpoint.restore(mngr, 2, abstract)
    assert float(checkpoint.restore(mngr, 1, abstract)["learner"]["params"]["w"][0]) == 1.0


def jax_struct(shape):
    import jax
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def test_failed_resume_keeps_config_json(root):
    """A resume that fails (the checkpoint does not match) leaves config.json and everything else as it was."""
    prior = root / "runs" / "prior"
    config = get_config()
    config.agent.core_hidden = 32
    before = snapshot(root)
    with pytest.raises(ValueError, match="agent.core_hidden"):
        training.train(config, str(prior), resume=True, cache_dir="/nonexistent/never-built")
    assert snapshot(root) == before


def test_dataset_files_fail_in_one_line(tmp_path):
    data = {"task": "imagenav", "episodes": []}
    path = str(tmp_path / "val.json.gz")
    episodes.write_dataset(path, data)
    raw = open(path, "rb").read()
    (tmp_path / "cut.json.gz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"cut.json.gz: the file is truncated"):
        episodes.load_episodes(str(tmp_path / "cut.json.gz"))
    (tmp_path / "plain.json.gz").write_text("{}")
    with pytest.raises(ValueError, match="plain.json.gz: not a gzip-compressed JSON dataset"):
        episodes.load_episodes(str(tmp_path / "plain.json.gz"))
    with pytest.raises(FileNotFoundError, match="missing.json.gz: no such episode dataset"):
        episodes.load_episodes(str(tmp_path / "missing.json.gz"))
    assert not [f for f in os.listdir(tmp_path) if ".tmp-" in f]  # the atomic write left no temp file


def test_episodes_cli_is_one_line(tmp_path, capsys):
    run_cli(episodes.main, ["--task", "imagenav", "--min-geodesic", "5", "--max-geodesic", "1", "--num-houses", "1",
                            "--out", str(tmp_path / "x.json.gz")], capsys, tmp_path, "--min-geodesic 5.0, --max-geodesic 1.0")


def test_goal_store_cli_loads_the_offline_clips(tmp_path, capsys):
    """`report` with the default offline model: a missing store is one line naming it (not 'unknown
    CLIP model'), and the loading registered 'tiny-vit' as well."""
    from psljax.clip import CLIP_LOADERS
    run_cli(goal_store._main, ["report", str(tmp_path / "missing.npz")], capsys, tmp_path, "missing.npz")
    assert "tiny-vit" in CLIP_LOADERS


# ------------------------------------------------------------------ the Python API
def one_room_scene(**primitive):
    room = Room(0, "bedroom", (0.0, 0.0, 4.0, 4.0), (0.5, 0.5, 0.5), "wood", (0.8, 0.8, 0.8), "stone")
    box = dict(kind="box", pos=(2.0, 2.0, 0.5), yaw=0.0, size=(0.5, 0.5, 0.5), color=(0.2, 0.3, 0.4), material="wood")
    return Scene(seed=7, split="train", rooms=(room,), structure=(Primitive(**{**box, **primitive}),), objects=())


@pytest.mark.parametrize("field,value,match", [
    ("pos", (float("nan"), 2.0, 0.5), "primitive 0's pos"),
    ("size", (-0.5, 0.5, 0.5), "primitive 0's size"),
    ("color", (0.2, 1.5, 0.4), "primitive 0's color"),
    ("yaw", float("inf"), "primitive 0's yaw"),
])
def test_scene_values_that_make_no_sense_are_refused(field, value, match):
    with pytest.raises(ValueError, match=f"scene 7: {match}"):
        pack_scene(one_room_scene(**{field: value}))


def test_scene_json_with_nan_is_refused():
    text = one_room_scene().to_json()
    assert '"ceiling_height": 2.6' in text
    with pytest.raises(ValueError, match="scene.ceiling_height = nan must be a finite number"):
        Scene.from_json(text.replace('"ceiling_height": 2.6', '"ceiling_height": NaN'))


@pytest.mark.parametrize("position,yaw,pitch,match", [
    ((np.nan, 1.0, 0.88), 0.0, 0.0, "position"),
    ((1.0, 1.0, 0.88), np.inf, 0.0, "yaw"),
    ((1.0, 1.0, 0.88), 0.0, 2.0, r"pitch = \[2.0\]: must be in \[-pi/2, pi/2\]"),
    ((1.0, 1.0, 0.88), 0.0, np.nan, "pitch"),
])
def test_camera_poses_that_make_no_sense_are_refused(position, yaw, pitch, match):
    with pytest.raises(ValueError, match=match):
        render.render(one_room_scene(), np.asarray(position), yaw, pitch, height=4, width=4, hfov_deg=79.0)


@pytest.mark.parametrize("temperature", [float("nan"), 0.0, -100.0, float("inf")])
def test_retrieval_temperature_is_range_checked(temperature):
    bank = jnp.eye(4)
    with pytest.raises(ValueError, match="semantic_expansion: temperature"):
        sb.semantic_expansion(jnp.ones(4), bank, temperature)
    with pytest.raises(ValueError, match="view_entropy: temperature"):
        goal_store.view_entropy(jnp.ones(4), bank, temperature)
    members = sb.build_support_bank(np.eye(4, dtype=np.float32), capacity=8, dtype=jnp.float32)
    with pytest.raises(ValueError, match="retrieve_goal: temperature"):
        sb.retrieve_goal(members, jnp.ones(4), temperature)


def test_semantic_expansion_of_an_empty_bank_is_refused():
    with pytest.raises(ValueError, match=r"semantic_expansion: the bank is empty \(N = 0\)"):
        sb.semantic_expansion(jnp.ones(4), jnp.zeros((0, 4)), 100.0)


def test_every_recipe_passes_validation():
    from configs import default, psl, zson
    for config in (get_config(), default.get_config(), default.get_config("gpu"), default.get_config("zson"),
                   default.get_config("gpu-spm_gvs"), psl.get_config(),
                   psl.get_config("spm_gvs"), zson.get_config()):
        config_check.validate(config)


def test_the_default_gpu_scale_keeps_the_first_stage_and_refuses_unknown_scales_and_rows():
    from configs import default
    cpu, gpu = default.get_config(), default.get_config("gpu")
    per_update = lambda c: c.ppo.num_envs * c.ppo.rollout_len
    assert gpu.env.curriculum_steps / per_update(gpu) == cpu.env.curriculum_steps / per_update(cpu) == 300
    assert gpu.total_steps == 2_396_160 and gpu.ppo.lr_decay_from == gpu.env.curriculum_steps == 614_400
    with pytest.raises(ValueError, match="configs/default.py: unknown scale or Table 4 row 'tpu'"):
        default.get_config("tpu")
    with pytest.raises(ValueError, match="unknown scale or Table 4 row 'gpu-nope'"):
        default.get_config("gpu-nope")
