"""Training end to end at toy scale: dataset, a few batches, ONNX export, parity, metadata, bad data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training tests need the train extra (torch)")

from efrs_service.cli import main  # noqa: E402
from efrs_service.config import PipelineConfig  # noqa: E402
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES  # noqa: E402
from efrs_service.perception.classifier import OnnxClassifier  # noqa: E402
from efrs_service.sensing import quaternion as quat  # noqa: E402
from efrs_service.training.augment import AugmentParams, augment_points, drop_pixels, tilt_imu  # noqa: E402
from efrs_service.training.dataset import DataRecipe, Dataset, ImageSet, build_dataset, walk_specs  # noqa: E402
from efrs_service.training.export import ParityError, check_parity, export_onnx, file_sha256  # noqa: E402
from efrs_service.training.model import EfrsCnn  # noqa: E402
from efrs_service.training.train import TrainingError, TrainOptions, train_and_export  # noqa: E402

TINY = DataRecipe(paper_per_class=10, paper_augmented_copies=1, train_walks=1, clean_walks=1, val_walks=1,
                  walk_duration_s=2.0)
OPTIONS = TrainOptions(epochs=1, batch_size=16, max_batches=4, seed=7, threads=1)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Dataset:
    return build_dataset(TINY, PipelineConfig(), tmp_path_factory.mktemp("cache"), workers=1)


def test_tiny_training_exports_a_model_the_service_accepts(tiny_dataset: Dataset, tmp_path: Path) -> None:
    config = PipelineConfig()
    out = tmp_path / "m.onnx"
    meta = train_and_export(tiny_dataset, OPTIONS, config, out)
    assert out.is_file() and (tmp_path / "m.json").is_file() and (tmp_path / "training_curve.png").is_file()
    on_disk = json.loads((tmp_path / "m.json").read_text())
    assert on_disk == json.loads(json.dumps(meta))
    assert on_disk["sha256"] == file_sha256(out)
    assert on_disk["class_names"] == list(CLASS_NAMES)
    assert on_disk["parity_max_abs_diff"] <= 1e-5
    assert on_disk["training"]["steps"] == 4 and on_disk["training"]["seed"] == 7
    assert on_disk["data"]["train_walk_images"] > 0 and on_disk["data"]["train_paper_images"] > 0
    classifier = OnnxClassifier(out, tmp_path / "m.json", config)
    p = classifier(tiny_dataset.val.images[0])
    assert p.shape == (NUM_CLASSES,) and p.dtype == np.float32 and p.sum() == pytest.approx(1.0, abs=1e-5)


def test_training_is_reproducible(tiny_dataset: Dataset, tmp_path: Path) -> None:
    a = train_and_export(tiny_dataset, OPTIONS, PipelineConfig(), tmp_path / "a.onnx", plot=False)
    b = train_and_export(tiny_dataset, OPTIONS, PipelineConfig(), tmp_path / "b.onnx", plot=False)
    assert a["sha256"] == b["sha256"]
    assert a["validation"] == b["validation"]


def test_dataset_cache_is_reused(tiny_dataset: Dataset) -> None:
    assert tiny_dataset.cache_path is not None and tiny_dataset.cache_path.is_file()
    again = build_dataset(TINY, PipelineConfig(), tiny_dataset.cache_path.parent, workers=1)
    assert np.array_equal(again.train.images, tiny_dataset.train.images)
    assert np.array_equal(again.val.labels, tiny_dataset.val.labels)


def test_splits_are_by_scene_never_by_frame(tiny_dataset: Dataset) -> None:
    train, val = tiny_dataset.train, tiny_dataset.val
    for source in (0, 1):
        train_groups = set(train.group[train.source == source].tolist())
        val_groups = set(val.group[val.source == source].tolist())
        assert train_groups and val_groups and not train_groups & val_groups
    assert not val.augmented.any()
    assert {s.seed for s in walk_specs(3, 1000, None)}.isdisjoint({s.seed for s in walk_specs(3, 5000, None)})


def test_parity_check_catches_a_model_that_differs(tmp_path: Path) -> None:
    model = EfrsCnn().eval()
    path = export_onnx(model, tmp_path / "p.onnx")
    images = (np.random.default_rng(0).random((4, 100, 100)) < 0.03).astype(np.uint8)
    assert check_parity(model, path, images) <= 1e-5
    with torch.no_grad():
        model.fc.bias += 1.0
        model.fc.bias[0] += 5.0
    with pytest.raises(ParityError, match="differs from PyTorch"):
        check_parity(model, path, images)


def _one_class(size: int = 100) -> ImageSet:
    n = 20
    return ImageSet(np.zeros((n, size, size), np.uint8), np.zeros(n, np.int64), np.zeros(n, np.int64),
                    np.arange(n), np.ones(n, bool), np.zeros(n, bool))  # fmt: skip


@pytest.mark.parametrize(("train", "message"), [(ImageSet.empty(100), "empty"), (_one_class(), "one class only")])
def test_empty_or_one_class_data_is_refused_and_writes_nothing(train: ImageSet, message: str, tmp_path: Path) -> None:
    dataset = Dataset(train, ImageSet.empty(100), TINY)
    with pytest.raises(TrainingError, match=message):
        train_and_export(dataset, OPTIONS, PipelineConfig(), tmp_path / "x.onnx")
    assert list(tmp_path.iterdir()) == []


def test_train_command_on_empty_data_exits_2_without_a_model(tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.onnx"
    code = main(["train", "--out", str(out), "--paper-per-class", "0", "--train-walks", "0", "--clean-walks", "0",
                 "--val-walks", "0", "--no-cache", "--workers", "1"])  # fmt: skip
    assert code == 2
    assert "training set is empty" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_train_command_rejects_bad_options(capsys) -> None:
    assert main(["train", "--epochs", "0"]) == 2
    assert "--epochs must be > 0" in capsys.readouterr().err


def test_augment_points_disturbs_but_keeps_a_profile() -> None:
    rng = np.random.default_rng(1)
    x = np.arange(0.0, 1.0, 0.002)
    pts = np.column_stack((x, 0.1 * x)).astype(np.float32)
    out = [augment_points(pts, rng, AugmentParams()) for _ in range(50)]
    assert all(o.shape[0] >= 20 and o.dtype == np.float32 for o in out)
    assert any(o.shape[0] < 0.8 * pts.shape[0] for o in out)  # dropout happens
    slopes = [np.degrees(np.arctan(np.polyfit(o[:, 0], o[:, 1], 1)[0])) for o in out]
    assert min(slopes) > 5.71 - 4.5 and max(slopes) < 5.71 + 4.5  # pitch error within the few degrees asked
    assert np.std(slopes) > 0.5


def test_tilt_imu_and_drop_pixels() -> None:
    from drivers.types import DepthFrame, ImuSample

    s = ImuSample(1, 2, (1.0, 0.0, 0.0, 0.0))
    tilted = tilt_imu(s, 3.0, 0.0)
    assert math.degrees(quat.angle_between(s.quaternion, tilted.quaternion)) == pytest.approx(3.0, abs=1e-6)
    frame = DepthFrame(0, 0, np.ones((171, 224, 3), np.float32), np.full((171, 224), 100, np.uint8))
    rng = np.random.default_rng(0)
    dropped = [drop_pixels(frame, rng, AugmentParams()) for _ in range(10)]
    assert all(d.confidence.shape == frame.confidence.shape for d in dropped)
    assert any((d.confidence == 0).mean() > 0.1 for d in dropped)
    assert (frame.confidence == 100).all()  # the original is untouched


def test_anticipate_label_is_the_class_ahead_once_it_covers_the_share() -> None:
    from types import SimpleNamespace

    from efrs_service.perception.classes import Terrain
    from efrs_service.training.dataset import frame_label

    transitions = [SimpleNamespace(to_class=Terrain.UP_STAIRS)]

    def truth(stairs_share: float, pure: bool = False, nxt: int | None = 0) -> SimpleNamespace:
        return SimpleNamespace(label=Terrain.LEVEL_GROUND if stairs_share < 0.5 else Terrain.UP_STAIRS, pure=pure,
                               next_transition=nxt, class_fractions=(1 - stairs_share, stairs_share, 0, 0, 0))

    assert frame_label(truth(0.2), transitions, "anticipate", 0.3) == Terrain.LEVEL_GROUND
    assert frame_label(truth(0.35), transitions, "anticipate", 0.3) == Terrain.UP_STAIRS
    assert frame_label(truth(0.35), transitions, "majority", 0.3) == Terrain.LEVEL_GROUND
    assert frame_label(truth(0.35, nxt=None), transitions, "anticipate", 0.3) == Terrain.LEVEL_GROUND
    # In view: the stairs cover 35 % of the window; they count once some of them is in the image.
    seen = truth(0.35)
    seen.visible_fractions = (0.98, 0.02, 0, 0, 0)
    assert frame_label(seen, transitions, "anticipate_visible", 0.3) == Terrain.LEVEL_GROUND
    seen.visible_fractions = (0.9, 0.1, 0, 0, 0)
    assert frame_label(seen, transitions, "anticipate_visible", 0.3) == Terrain.UP_STAIRS
    # A landing hidden above the camera: the window is mostly level, the image shows stairs.
    hidden = truth(0.4)
    hidden.class_fractions, hidden.label = (0.6, 0.4, 0, 0, 0), Terrain.LEVEL_GROUND
    hidden.visible_fractions = (0.03, 0.97, 0, 0, 0)
    assert frame_label(hidden, [SimpleNamespace(to_class=Terrain.LEVEL_GROUND)], "anticipate_visible", 0.3) \
        == Terrain.UP_STAIRS
    with pytest.raises(ValueError, match="walk_label"):
        DataRecipe(walk_label="latest")


def test_randomised_walks_are_the_evaluation_family_with_the_mount_left_off() -> None:
    from efrs_service.evaluation.families import RANDOMISED_SCENARIOS
    from efrs_service.simulation.conditions import sample_conditions
    from efrs_service.training.dataset import RANDOMISED_SCENARIOS as TRAINING_SCENARIOS
    from efrs_service.training.dataset import randomised_walk_specs, simulate_spec

    assert TRAINING_SCENARIOS == RANDOMISED_SCENARIOS
    specs = randomised_walk_specs(16, 20000, 2.0)
    assert [s.seed for s in specs] == list(range(20000, 20016)) and all(s.randomised for s in specs)
    assert {s.scenario.rsplit("_", 1)[0] for s in specs} == set(RANDOMISED_SCENARIOS)
    assert any(s.scenario.startswith("on_") for s in specs)
    config = PipelineConfig()
    walk = simulate_spec(specs[1], config)
    conditions = sample_conditions(np.random.default_rng([20001, 12]))
    assert walk.scenario.fps == conditions.fps and walk.meta["conditions"] == conditions.to_dict()
    nominal = np.asarray(config.mount.camera_to_imu, dtype=float)
    off = math.degrees(math.acos(np.clip((np.trace(walk.mount.T @ nominal) - 1) / 2, -1, 1)))
    assert off == pytest.approx(math.hypot(*conditions.mount_error_deg), abs=0.05) and off > 0.1


def test_recipe_key_covers_the_randomised_walks_and_keeps_old_names() -> None:
    config = PipelineConfig()
    assert DataRecipe(randomised_walk_seed=30000).key(config) == DataRecipe().key(config)  # none drawn: unchanged
    keys = {DataRecipe(randomised_walks=n, randomised_walk_seed=s).key(config) for n, s in ((0, 0), (8, 20000),
                                                                                       (16, 20000), (8, 21000))}
    assert len(keys) == 4
    assert "randomised_walks" in DataRecipe(randomised_walks=8).to_dict()
    assert "randomised_walks" not in DataRecipe().to_dict()  # the shipped metadata of older models reads back


@pytest.fixture(scope="module")
def randomised_dataset(tmp_path_factory) -> Dataset:
    # Module scope, as `tiny_dataset`: tqdm's monitor thread outlives the build.
    recipe = DataRecipe(paper_per_class=4, paper_augmented_copies=0, train_walks=0, clean_walks=0, val_walks=0,
                        walk_duration_s=2.0, randomised_walks=1, randomised_walk_seed=20001)
    return build_dataset(recipe, PipelineConfig(), tmp_path_factory.mktemp("randomised"), workers=1)


def test_tiny_dataset_with_a_randomised_walk(randomised_dataset: Dataset) -> None:
    data = randomised_dataset
    walk = data.train.source == 1
    assert walk.any() and set(data.train.group[walk].tolist()) == {20001}
    assert data.train.augmented[walk].any() and not data.train.augmented[walk].all()


def test_train_command_refuses_held_out_randomised_seeds(capsys) -> None:
    assert main(["train", "--randomised-walks", "4", "--randomised-seed", "11030"]) == 2
    assert "overlap the evaluation's held-out randomised seeds 11000-11031" in capsys.readouterr().err
    assert main(["train", "--randomised-walks", "40", "--randomised-seed", "11990"]) == 2
    assert "12000-12031" in capsys.readouterr().err
