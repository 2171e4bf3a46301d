"""The learned decoder behind the realistic model's filter bound (`training/filter_bound.py`)."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the filter bound trains with torch (the train extra)")

from efrs_service.evaluation.sequences import load_sequences, save_sequences  # noqa: E402
from efrs_service.perception.classes import NUM_CLASSES  # noqa: E402
from efrs_service.training import filter_bound as B  # noqa: E402

SEQUENCES = Path(__file__).resolve().parents[1] / "models" / "evaluation" / "sequences.npz"


def _scores(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).dirichlet(np.ones(NUM_CLASSES), size=n)
    return p


def test_features_are_the_top_class_and_its_probability() -> None:
    p = _scores(20)
    f = B.features(p)
    assert f.shape == (20, NUM_CLASSES + 1)
    np.testing.assert_array_equal(f[:, :NUM_CLASSES].argmax(axis=1), p.argmax(axis=1))
    np.testing.assert_array_equal(f[:, :NUM_CLASSES].sum(axis=1), 1.0)
    np.testing.assert_allclose(f[:, -1], p.max(axis=1), rtol=1e-6)


@pytest.mark.parametrize("bad", [np.zeros((4, 3)), np.full((4, NUM_CLASSES), np.nan), np.zeros(NUM_CLASSES)])
def test_features_refuse_what_is_no_score_sequence(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="class probabilities"):
        B.features(bad)


def test_a_causal_decoder_does_not_look_ahead_and_a_bidirectional_one_does() -> None:
    torch.manual_seed(0)
    p = _scores(60)
    later = p.copy()
    later[40:] = _scores(20, seed=1)
    for causal in (True, False):
        decoder = B.Decoder(hidden=8, causal=causal)
        with torch.no_grad():
            a = decoder(torch.from_numpy(B.features(p))[None])[0, :40]
            b = decoder(torch.from_numpy(B.features(later))[None])[0, :40]
        assert torch.equal(a, b) == causal


def test_a_lagged_decoder_looks_exactly_its_lag_ahead() -> None:
    torch.manual_seed(0)
    decoder = B.Decoder(hidden=8, causal=True, lag_frames=2)
    p = _scores(60)
    later = p.copy()
    later[40:] = _scores(20, seed=1)
    with torch.no_grad():
        a = decoder(torch.from_numpy(B.features(p))[None])[0]
        b = decoder(torch.from_numpy(B.features(later))[None])[0]
    assert a.shape == (60, NUM_CLASSES) and decoder.name == "decoder_lag_2"
    assert torch.equal(a[:38], b[:38])  # frame 37 has seen up to frame 39
    assert not torch.equal(a[38], b[38])
    with pytest.raises(ValueError, match="only for a causal decoder"):
        B.Decoder(hidden=8, causal=False, lag_frames=1)


def test_a_lagged_decoder_is_charged_its_lag(monkeypatch: pytest.MonkeyPatch) -> None:
    walks = [s for s in load_sequences(SEQUENCES) if len(s.label) > 120][:1]
    # A decoder that gives the raw classes switches with them: its only delay is the lag.
    monkeypatch.setattr(B, "decode", lambda _decoder, probabilities, bias=None: probabilities.argmax(axis=1))
    for lag in (0, 2):
        measured = B.measure(B.Decoder(hidden=4, causal=True, lag_frames=lag), walks, "indoor", seeds=range(100, 101))
        name = "decoder_lag_2" if lag else "decoder_causal"
        assert measured["filters"][name]["added_delay_frames"] == pytest.approx(lag)
        assert measured["filters"][name]["accuracy_pure"] == measured["filters"]["raw"]["accuracy_pure"]


def test_training_learns_the_model_and_decodes_every_frame() -> None:
    walks = [s for s in load_sequences(SEQUENCES) if len(s.label) > 120][:3]
    assert walks, "the shipped evaluation sequences hold walks"
    options = B.BoundOptions(steps=120, hidden=16, chunk_frames=120, batch=8, redraw_every=10, threads=1)
    decoder, losses = B.train_decoder(walks, options)
    assert len(losses) == 120
    assert np.mean(losses[-10:]) < 0.4 * np.mean(losses[:10])
    out = B.decode(decoder, walks[0].probabilities)
    assert out.shape == walks[0].label.shape and out.dtype == np.int64
    assert set(np.unique(out)) <= set(range(NUM_CLASSES))
    measured = B.measure(decoder, walks[:1], "indoor", seeds=range(100, 101), bias=np.zeros(NUM_CLASSES))
    assert set(measured["filters"]) == {"raw", "median_centred_7", "decoder_causal", "decoder_causal_biased"}
    assert all(0.0 <= row["accuracy_pure"] <= 1.0 for row in measured["filters"].values())
    assert measured["filters"]["raw"]["added_delay_frames"] == 0.0
    assert measured["filters"]["decoder_causal_biased"] == measured["filters"]["decoder_causal"]
    # The offsets are chosen for the lowest class on the tuning seeds: never worse there than none.
    seeds = range(0, 2)
    bias = B.tune_bias(decoder, walks, "indoor", seeds=seeds)
    assert bias.shape == (NUM_CLASSES,)
    tuned = B.measure(decoder, walks, "indoor", seeds=seeds, bias=bias)["filters"]
    assert tuned["decoder_causal_biased"]["lowest_class"][1] >= tuned["decoder_causal"]["lowest_class"][1]


def test_bad_options_are_refused_by_name(tmp_path: Path) -> None:
    walks = load_sequences(SEQUENCES)[:2]
    with pytest.raises(ValueError, match="environment must be one of"):
        B.train_decoder(walks, B.BoundOptions(environment="moon"))
    with pytest.raises(ValueError, match="no training walk is longer than 100000 frames"):
        B.train_decoder(walks, B.BoundOptions(chunk_frames=100_000))
    with pytest.raises(SystemExit) as exit_:
        B.main([str(tmp_path / "missing.npz"), str(SEQUENCES)])
    assert exit_.value.code == 2


def test_the_command_trains_measures_and_saves(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    walks = [s for s in load_sequences(SEQUENCES) if len(s.label) > 400]
    save_sequences(walks[:2], tmp_path / "train.npz")
    save_sequences(walks[2:3], tmp_path / "report.npz")
    saved = tmp_path / "decoder.pt"
    assert B.main([str(tmp_path / "train.npz"), str(tmp_path / "report.npz"), "--steps", "2", "--threads", "1",
                   "--lag-frames", "1", "--save", str(saved)]) == 0  # fmt: skip
    result = json.loads(capsys.readouterr().out)
    assert result["seeds"] == [100, 104] and len(result["bias"]) == NUM_CLASSES
    assert {"raw", "median_centred_7", "decoder_lag_1", "decoder_lag_1_biased"} <= set(result["filters"])
    assert any(name.startswith("hmm_") for name in result["filters"])  # the configured filter, to compare with
    checkpoint = torch.load(saved)
    assert checkpoint["options"]["lag_frames"] == 1 and checkpoint["bias"] == pytest.approx(result["bias"], abs=1e-3)
