"""The options for CPU-sized runs: the quarter-turn, mirror and reversal augmentations are exact (a rolled or
mirrored camera, its flow mapped with it, the same trajectory backwards), and the encoder options leave the paper
preset (and older checkpoints) unchanged."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from _synthetic import make_dataset

from endocal.errors import EndoError
from endocal.geometry import matrix_to_rotvec, pose6d_to_matrix, poses_from_steps
from endotrain.checkpoint import load_checkpoint
from endotrain.config import Config, ModelConfig, TrainConfig, preset, validate
from endotrain.data import mirror_flow, mirror_window, quarter_turn, reverse_window, turn_flow
from endotrain.model import MotionPolicyNet
from endotrain.model.encoders import PairEncoder
from endotrain.train import train

SIZE = 33  # odd, so the image centre is a pixel centre and rot90 is exact about it
F = 20.0


def _render(points_cam: np.ndarray) -> np.ndarray:
    """A sparse image: one lit pixel per point, centred pinhole with square pixels (the dataset's geometry)."""
    img = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
    c = (SIZE - 1) / 2
    u = np.round(F * points_cam[:, 0] / points_cam[:, 2] + c).astype(int)
    v = np.round(F * points_cam[:, 1] / points_cam[:, 2] + c).astype(int)
    inside = (u >= 0) & (u < SIZE) & (v >= 0) & (v < SIZE)
    img[v[inside], u[inside]] = 255
    return img


def _window(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene points in camera t, the step actions of a window and an anchored state."""
    points_t = np.column_stack([rng.uniform(-6, 6, (40, 2)), rng.uniform(15, 30, 40)])
    steps = np.column_stack([rng.normal(0, 0.01, (8, 3)), rng.normal(0, 0.4, (8, 3))])
    return points_t, steps, np.array([0.1, -0.2, 0.3, 5.0, -3.0, 40.0])


def _seen_at_tk(points_t: np.ndarray, steps6d: np.ndarray) -> np.ndarray:
    """The points in camera t + k after the window's steps."""
    T_t_tk = poses_from_steps(np.eye(4), pose6d_to_matrix(steps6d))[-1]
    return (np.linalg.inv(T_t_tk) @ np.column_stack([points_t, np.ones(len(points_t))]).T).T[:, :3]


@pytest.mark.parametrize("kind", ["turn 0", "turn 1", "turn 2", "turn 3", "mirror"])
def test_roll_and_mirror_are_the_image_pair_of_the_mapped_camera(kind):
    """Every camera of the sequence, the anchor's too, mapped by Q (a roll by 90 deg per turn, or a reflection):
    the returned images are what that camera sees, the steps move the mapped scene as the images do, and the
    anchored state is ``Q T Q^-1``."""
    rng = np.random.default_rng(3)
    points_t, steps, state = _window(rng)
    img_t, img_tk = _render(points_t), _render(_seen_at_tk(points_t, steps))
    if kind == "mirror":
        Q = np.diag([-1.0, 1.0, 1.0])
        out = mirror_window(img_t, img_tk, state, steps)
        assert np.allclose(mirror_window(*out)[2], state) and np.allclose(mirror_window(*out)[3], steps)
    else:
        turns = int(kind.split()[1])
        Q = np.linalg.matrix_power(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), turns)
        out = quarter_turn(img_t, img_tk, state, steps, turns)
        back = quarter_turn(*out, (4 - turns) % 4)
        assert np.array_equal(back[0], img_t) and np.allclose(back[2], state) and np.allclose(back[3], steps)
    mapped_t, mapped_tk, state_q, steps_q = out
    assert np.array_equal(mapped_t, _render(points_t @ Q.T))
    assert np.array_equal(mapped_tk, _render(_seen_at_tk(points_t @ Q.T, steps_q)))
    T_q = np.eye(4)
    T_q[:3, :3] = Q
    assert np.allclose(pose6d_to_matrix(state_q), T_q @ pose6d_to_matrix(state) @ T_q.T)


def test_flow_maps_with_the_rolled_and_mirrored_frames():
    """``turn_flow`` and ``mirror_flow`` give the chained flow of the turned or mirrored frames (Farneback is
    equivariant to these maps of the pixel grid), so the augmentations stay exact with ``[model] chained_flow``."""
    import cv2

    from endotrain.model.flow import chained_flow, scaled_flow

    rng = np.random.default_rng(1)
    texture = _blurred_noise(rng, 200)
    # a roll, a zoom and a shift about a point off the crop's centre: the field differs from pixel to pixel, so a
    # field turned the wrong way or not flipped differs from the measured one by a third of the flow or more
    frames = []
    for i in range(9):
        M = cv2.getRotationMatrix2D((70.0, 95.0), 1.5 * i, 1.0 + 0.012 * i)
        M[:, 2] += (1.0 * i, 0.5 * i)
        frames.append(cv2.warpAffine(texture, M, (200, 200), flags=cv2.INTER_LINEAR)[76:124, 76:124])
    frames = np.stack(frames)
    flow = scaled_flow(chained_flow(frames))
    inner = (slice(None), slice(8, -8), slice(8, -8))
    size = np.abs(flow[inner]).mean()  # Farneback's pyramid is equivariant up to its rounding: 0.05 % of this
    assert np.abs(flow[inner] - flow[inner].mean(axis=(1, 2), keepdims=True)).mean() > 0.2 * size
    for turns in range(1, 4):
        turned = scaled_flow(chained_flow(np.ascontiguousarray(np.rot90(frames, turns, axes=(1, 2)))))
        assert np.abs(turned - turn_flow(flow, turns))[inner].mean() < 0.01 * size
    mirrored = scaled_flow(chained_flow(np.ascontiguousarray(frames[:, :, ::-1])))
    assert np.abs(mirrored - mirror_flow(flow))[inner].mean() < 0.01 * size
    assert np.abs(mirrored - flow[:, :, ::-1])[inner].mean() > 0.5 * size  # the sign of du matters


def test_reversed_window_runs_the_same_trajectory_backwards():
    rng = np.random.default_rng(5)
    steps = np.column_stack([rng.normal(0, 0.02, (8, 3)), rng.normal(0, 0.5, (8, 3))])
    state = np.array([0.3, 0.1, -0.2, 1.0, 2.0, 30.0])
    img_t, img_tk = np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 7, np.uint8)
    poses = poses_from_steps(pose6d_to_matrix(state), pose6d_to_matrix(steps))
    rev_t, rev_tk, rev_state, rev_steps = reverse_window(img_t, img_tk, state, steps)
    assert rev_t is img_tk and rev_tk is img_t
    # the reversed window starts where the original ended and visits the same poses in the opposite order
    assert np.allclose(poses_from_steps(pose6d_to_matrix(rev_state), pose6d_to_matrix(rev_steps)), poses[::-1])
    back = reverse_window(*reverse_window(img_t, img_tk, state, steps))
    assert np.allclose(back[2], state) and np.allclose(back[3], steps)


def test_state_noise_perturbs_the_reversed_windows_own_state(tmp_path):
    """A reversed training window's state is its last pose ``T_{t+k}`` times the noise: pure rotation noise moves
    no translation, whatever the window's motion (noise drawn at ``T_t`` and carried through the reversal would)."""
    from endotrain.data import TrainingNoise, WindowDataset

    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    noise = TrainingNoise(np.radians(5.0), 0.0, 100, 0, reverse=True)
    windows = WindowDataset(root, "val", 8, 32, cache=True, noise=noise)
    plain = WindowDataset(root, "val", 8, 32, cache=True)
    reversed_seen = 0
    for index in range(len(windows)):
        item, raw = windows[index], plain[index]
        if not torch.equal(item["img_t"], raw["img_tk"]):
            continue
        reversed_seen += 1
        T_t_tk = poses_from_steps(np.eye(4), pose6d_to_matrix(raw["action"].double().numpy()))[-1]
        T_end = pose6d_to_matrix(raw["state"].double().numpy()) @ T_t_tk
        delta = np.linalg.inv(T_end) @ pose6d_to_matrix(item["state"].double().numpy())
        assert np.abs(delta[:3, 3]).max() < 1e-3  # mm (float32 states)
        assert np.degrees(np.linalg.norm(matrix_to_rotvec(delta[:3, :3]))) > 0.1
    assert reversed_seen >= 3


def test_paper_preset_keeps_the_design_encoder_and_old_checkpoints_load():
    paper = preset("paper")
    assert not paper.model.difference_image and paper.model.pooled_size == 1
    assert not paper.model.flow_input and not paper.model.aux_regression
    assert not paper.train.quarter_turns and not paper.train.reverse_windows
    assert paper.diffusion.inference_steps == 10 and paper.diffusion.spacing == "leading"
    data = preset("tiny").to_dict()
    for key in ("difference_image", "pooled_size", "flow_input", "aux_regression"):  # written before these existed
        data["model"].pop(key)
    for key in ("quarter_turns", "reverse_windows", "mirror"):
        data["train"].pop(key)
    old = Config.from_dict(data)
    assert not old.model.difference_image and old.model.pooled_size == 1
    assert not old.train.quarter_turns and not old.train.reverse_windows and not old.train.mirror
    assert not old.model.flow_input and not old.model.aux_regression
    torch.manual_seed(0)
    net = MotionPolicyNet(old.model)
    state = net.state_dict()
    assert state["pair_encoder.head.1.weight"].shape == (old.model.visual_dim, old.model.joint_width)
    MotionPolicyNet(old.model).load_state_dict(state)


def test_difference_and_grid_pooling_change_only_the_input_and_head():
    cfg = ModelConfig(stem_widths=(8, 16), joint_width=32, visual_dim=24)
    enc = PairEncoder(cfg.stem_widths, cfg.joint_width, cfg.visual_dim, 8, difference=True, pooled_size=3)
    assert enc.stem[0][0].in_channels == 6 and enc.head[1].in_features == 32 * 9
    img_t, img_tk = torch.rand(2, 3, 48, 48) * 2 - 1, torch.rand(2, 3, 48, 48) * 2 - 1
    out = enc(img_t, img_tk)
    assert out.shape == (2, 24)
    assert torch.allclose(enc(img_t[:1], img_tk[:1]), out[:1], atol=1e-5)  # per-sample: no batch coupling


def test_cosine_schedule_and_augmentations_resume_exactly(tmp_path):
    """A killed run with every tiny option on continues exactly (all of them are functions of step and index)."""
    torch.set_num_threads(1)
    root = make_dataset(tmp_path / "ds", frames={"train": 40, "val": 30, "test": 30})
    cfg = Config(preset="micro",
                 model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                   state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16,
                                   difference_image=True, pooled_size=2),
                 train=TrainConfig(epochs=2, batch_size=8, lr=1e-3, lr_schedule="cosine", quarter_turns=True,
                                   reverse_windows=True, mirror=True, num_workers=0, cache_images=True,
                                   val_max_windows=8))
    full = train(root, tmp_path / "full", cfg, device="cpu")
    steps = len(full.step_losses)
    train(root, tmp_path / "killed", cfg, device="cpu", stop_after_steps=steps // 2 + 1)
    resumed = train(root, tmp_path / "killed", cfg, device="cpu", resume=True)
    assert resumed.step_losses == pytest.approx(full.step_losses, abs=1e-6)
    with pytest.raises(EndoError, match="lr_schedule"):
        validate(Config(train=TrainConfig(lr_schedule="linear")))


def test_compiled_training_step_matches_eager(tmp_path, monkeypatch):
    """``[train] compile`` trains the same network through torch.compile: the step losses of a compiled run follow
    the eager run's, and its checkpoint loads into a plain network (the compiled module shares the weights and is
    not what is saved). The graph is traced by TorchDynamo and AOTAutograd as on a GPU, with the ``aot_eager``
    backend so that the test does not spend minutes in Inductor's C++ code generation."""
    torch.set_num_threads(1)
    root = make_dataset(tmp_path / "ds", frames={"train": 24, "val": 30, "test": 30})
    modes = []

    def traced(model, mode):
        modes.append(mode)
        return torch_compile(model, backend="aot_eager")

    torch_compile = torch.compile
    monkeypatch.setattr(torch, "compile", traced)

    def micro(mode: str) -> Config:
        return Config(preset="micro",
                      model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                        state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16),
                      train=TrainConfig(epochs=1, batch_size=8, lr=1e-3, num_workers=0, cache_images=True,
                                        val_max_windows=8, compile=mode))

    eager = train(root, tmp_path / "eager", micro("off"), device="cpu")
    assert modes == []
    compiled = train(root, tmp_path / "compiled", micro("reduce-overhead"), device="cpu")
    assert modes == ["reduce-overhead"]
    assert compiled.step_losses == pytest.approx(eager.step_losses, rel=1e-4)
    ckpt = load_checkpoint(tmp_path / "compiled" / "best.pt")
    assert not any(key.startswith("_orig_mod") for key in ckpt["model"])
    with pytest.raises(EndoError, match="compile"):
        TrainConfig(compile="fast")


def test_chained_flow_follows_a_shift_the_two_frame_flow_misses():
    """Textured content moving 2 px a frame: over 8 frames (16 px at 48 px) Farneback between the two end frames
    is out of its reach, the flow chained through the frames between recovers the shift."""
    from endotrain.model.flow import chained_flow, two_frame_flow

    rng = np.random.default_rng(0)
    texture = _blurred_noise(rng, 200)
    frames = np.stack([texture[60:108, 60 + 2 * i:108 + 2 * i] for i in range(9)])
    inner = (slice(8, -20), slice(8, -20))  # away from where content leaves the view
    chained = np.median(chained_flow(frames)[inner], axis=(0, 1))
    direct = np.median(two_frame_flow(frames[:1], frames[-1:])[0][inner], axis=(0, 1))
    assert np.allclose(chained, [-16.0, 0.0], atol=0.5)
    assert np.linalg.norm(direct - [-16.0, 0.0]) > 5.0


def _blurred_noise(rng: np.random.Generator, size: int) -> np.ndarray:
    """An RGB texture of blurred, equalised noise (trackable at every scale the test uses)."""
    import cv2

    grey = cv2.GaussianBlur((rng.random((size, size)) * 255).astype(np.uint8), (0, 0), 1.5)
    return cv2.cvtColor(cv2.equalizeHist(grey), cv2.COLOR_GRAY2RGB)


def test_chained_flow_config_data_and_policy(tmp_path):
    """``[model] chained_flow``: refused without the flow input or with the augmentations that would change the
    frames; the dataset's items carry the chained flow of their own frames (cached or read from the shard); a
    trained policy refuses to predict without every window frame and evaluates through ``predict_windows``."""
    from endocal.dataset.shard import read_shard
    from endotrain.data import WindowDataset, resize_images
    from endotrain.eval.evaluate import EvalConfig, predict_windows
    from endotrain.model.flow import chained_flow, scaled_flow
    from endotrain.policy import Policy

    with pytest.raises(EndoError, match="needs flow_input"):
        validate(Config(model=ModelConfig(chained_flow=True)))
    with pytest.raises(EndoError, match="reverse_windows"):
        validate(Config(model=ModelConfig(flow_input=True, chained_flow=True), train=TrainConfig(reverse_windows=True)))
    validate(Config(model=ModelConfig(flow_input=True, chained_flow=True), train=TrainConfig(quarter_turns=True,
                                                                                            mirror=True)))
    torch.set_num_threads(1)
    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    cached = WindowDataset(root, "val", 8, 32, cache=True, chained_flow=True)
    read = WindowDataset(root, "val", 8, 32, chained_flow=True)
    for index in (0, len(cached) - 1):
        t = int(cached.starts[index])
        assert np.allclose(cached[index]["flow"].numpy(), read[index]["flow"].numpy(), atol=1e-5)
        frames = resize_images(read_shard(cached.shard_paths[cached.seq_index[index]]).images[t:t + 9], 32)
        assert np.allclose(cached[index]["flow"].numpy(), scaled_flow(chained_flow(frames)), atol=1e-5)
    cfg = Config(preset="micro",
                 model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                   state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16, flow_input=True,
                                   chained_flow=True),
                 train=TrainConfig(epochs=1, batch_size=8, lr=1e-3, num_workers=0, cache_images=True,
                                   val_max_windows=8))
    train(root, tmp_path / "run", cfg, device="cpu")
    policy = Policy.load(tmp_path / "run" / "best.pt")
    assert policy.needs_window_frames
    test = read_shard(WindowDataset(root, "test", 8, 32).shard_paths[0])
    with pytest.raises(ValueError, match="pass frames"):
        policy.predict(test.images[:2], test.images[8:10], test.pose6d[:2])
    starts = np.array([0, 5])
    frames = test.images[starts[:, None] + np.arange(9)]
    direct = policy.predict(test.images[starts], test.images[starts + 8], test.pose6d[starts], frames=frames)
    assert np.allclose(predict_windows(policy, test, starts, EvalConfig()), direct)


def test_augmented_windows_carry_the_chained_flow_of_their_mapped_frames(tmp_path):
    """With ``quarter_turns`` and ``mirror`` each training item's images are one of the eight rolls and mirrorings of
    its recorded frames, and its cached chained flow is the flow of those mapped frames."""
    from endocal.dataset.shard import read_shard
    from endotrain.data import TrainingNoise, WindowDataset, resize_images
    from endotrain.model.flow import chained_flow, scaled_flow

    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    noise = TrainingNoise(0.0, 0.0, 100, 0, quarter_turns=True, mirror=True)
    augmented = WindowDataset(root, "val", 8, 32, cache=True, noise=noise, chained_flow=True)
    seen = set()
    for index in range(len(augmented)):
        item, t = augmented[index], int(augmented.starts[index])
        frames = resize_images(read_shard(augmented.shard_paths[augmented.seq_index[index]]).images[t:t + 9], 32)
        for turns, flip in itertools.product(range(4), (False, True)):
            mapped = np.rot90(frames, turns, axes=(1, 2))
            mapped = np.ascontiguousarray(mapped[:, :, ::-1] if flip else mapped)
            if np.array_equal(item["img_t"].numpy(), mapped[0]) and np.array_equal(item["img_tk"].numpy(), mapped[-1]):
                # Farneback's pyramid is equivariant to these maps up to a few per cent of the flow on 32 px frames
                measured = scaled_flow(chained_flow(mapped))
                assert np.abs(item["flow"].numpy() - measured).mean() < 0.1 * np.abs(measured).mean()
                # and the state and steps are those of the camera mapped as the images are
                want = quarter_turn(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)), augmented.states[index],
                                    augmented.actions[index], turns)
                want = mirror_window(*want) if flip else want
                assert np.allclose(item["state"].numpy(), want[2], atol=1e-5)
                assert np.allclose(item["action"].numpy(), want[3], atol=1e-6)
                seen.add((turns, flip))
                break
        else:
            pytest.fail(f"window {index}'s images are no turn or mirror of its frames")
    assert len(seen) >= 4


def test_photometric_jitter_scales_both_frames_by_one_gain_and_leaves_the_other_draws(tmp_path):
    """``brightness_jitter`` / ``colour_jitter`` multiply both frames of a window by the same per-channel gains, and
    change none of the window's other draws (state noise, timestep, noise, roll), its flow or its targets."""
    from endotrain.data import TrainingNoise, WindowDataset

    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    plain = TrainingNoise(0.05, 2.0, 100, 0, quarter_turns=True)
    jittered = TrainingNoise(0.05, 2.0, 100, 0, quarter_turns=True, brightness_jitter=0.3, colour_jitter=0.1)
    a = WindowDataset(root, "val", 8, 32, cache=True, noise=plain, chained_flow=True)
    b = WindowDataset(root, "val", 8, 32, cache=True, noise=jittered, chained_flow=True)
    gains = []
    for index in range(0, len(a), 3):
        item_a, item_b = a[index], b[index]
        for key in ("state", "action", "eps", "t", "flow"):
            assert torch.equal(item_a[key], item_b[key]), key
        ratios = []
        for key in ("img_t", "img_tk"):
            src, out = item_a[key].numpy().astype(float), item_b[key].numpy().astype(float)
            unclipped = (src > 20) & (out < 250)  # away from rounding at black and from clipping at white
            ratios.append([np.median(out[..., c][unclipped[..., c]] / src[..., c][unclipped[..., c]])
                           for c in range(3)])
        assert np.allclose(ratios[0], ratios[1], rtol=0.03)  # the same gains on both frames
        gains.append(ratios[0])
    gains = np.log(np.array(gains))
    assert 0.1 < gains.mean(axis=1).std() < 0.6  # the common gain's spread, log-std 0.3 drawn
    assert np.ptp(gains, axis=1).mean() > 0.02  # the channels differ


@pytest.mark.parametrize("value", [-0.1, float("nan")])
def test_negative_or_nan_jitter_is_refused(value):
    with pytest.raises(EndoError, match="brightness_jitter"):
        TrainConfig(brightness_jitter=value)
    with pytest.raises(EndoError, match="colour_jitter"):
        TrainConfig(colour_jitter=value)


def test_dis_flow_estimator_reaches_data_and_policy(tmp_path):
    """``[model] flow_estimator = "dis"``: the cached and the read windows carry DIS's chained flow (not
    Farneback's), a trained policy recomputes the same at inference, and an unknown estimator is one error."""
    from endocal.dataset.shard import read_shard
    from endotrain.data import WindowDataset, resize_images
    from endotrain.eval.evaluate import EvalConfig, predict_windows
    from endotrain.model.flow import chained_flow, scaled_flow
    from endotrain.policy import Policy

    with pytest.raises(EndoError, match=r"\[model\] flow_estimator"):
        validate(Config(model=ModelConfig(flow_input=True, chained_flow=True, flow_estimator="lucas-kanade")))
    torch.set_num_threads(1)
    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    cached = WindowDataset(root, "val", 8, 32, cache=True, chained_flow=True, flow_estimator="dis")
    read = WindowDataset(root, "val", 8, 32, chained_flow=True, flow_estimator="dis")
    t = int(cached.starts[0])
    frames = resize_images(read_shard(cached.shard_paths[cached.seq_index[0]]).images[t:t + 9], 32)
    dis = scaled_flow(chained_flow(frames, "dis"))
    assert np.allclose(cached[0]["flow"].numpy(), dis, atol=1e-5)
    assert np.allclose(read[0]["flow"].numpy(), dis, atol=1e-5)
    assert np.abs(dis - scaled_flow(chained_flow(frames))).max() > 1e-2  # not Farneback's
    cfg = Config(preset="micro",
                 model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                   state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16, flow_input=True,
                                   chained_flow=True, flow_estimator="dis"),
                 train=TrainConfig(epochs=1, batch_size=8, lr=1e-3, num_workers=0, cache_images=True,
                                   val_max_windows=8))
    train(root, tmp_path / "run", cfg, device="cpu")
    policy = Policy.load(tmp_path / "run" / "best.pt")
    assert policy.config.model.flow_estimator == "dis"
    seq = read_shard(WindowDataset(root, "test", 8, 32).shard_paths[0])
    starts = np.array([0, 5])
    frames = seq.images[starts[:, None] + np.arange(9)]
    args = (seq.images[starts], seq.images[starts + 8], seq.pose6d[starts])
    with_dis = policy.predict(*args, frames=frames)
    assert np.allclose(predict_windows(policy, seq, starts, EvalConfig()), with_dis)
    policy.config.model.flow_estimator = "farneback"  # the same weights fed Farneback's flow predict otherwise
    assert not np.allclose(policy.predict(*args, frames=frames), with_dis, atol=1e-4)


def test_both_flow_estimators_feed_farneback_then_dis(tmp_path):
    """``flow_estimator = "both"``: each window carries the two chained flows (Farneback's, then DIS's), each
    rolled and mirrored with the window as its own estimator's is, and the encoder reads their four channels."""
    from endotrain.data import TrainingNoise, WindowDataset
    from endotrain.model.encoders import FLOW_GRID

    root = make_dataset(tmp_path / "ds", frames={"train": 30, "val": 20, "test": 20})
    noise = TrainingNoise(0.0, 0.0, 100, 0, quarter_turns=True, mirror=True)
    both, farneback, dis = (WindowDataset(root, "val", 8, 32, cache=True, chained_flow=True, flow_estimator=name,
                                          noise=noise) for name in ("both", "farneback", "dis"))
    for index in (0, len(both) - 1):
        flow = both[index]["flow"].numpy()
        assert flow.shape == (2, 2, 32, 32)
        assert np.array_equal(flow[0], farneback[index]["flow"].numpy())
        assert np.array_equal(flow[1], dis[index]["flow"].numpy())
    encoder = PairEncoder((8, 16), 32, 32, 8, flow=True, pooled_size=3, flow_estimator="both")
    assert encoder.stem[0][0].in_channels == 3 + 4
    assert encoder.head[1].in_features == 32 * 9 + 4 * FLOW_GRID**2
    images = torch.zeros(2, 3, 32, 32)
    assert encoder(images, images, torch.from_numpy(np.stack([flow, flow]))).shape == (2, 32)
