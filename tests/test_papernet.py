"""The port of the paper authors' SDP network (companion/train/papernet.py)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from companion.errors import ModelError
from companion.train.papernet import (
    PAPER_NETWORK_DIR,
    PaperDetector,
    PaperFilter,
    PaperWeights,
    Variant,
    detect,
    paper_features,
)

if not PAPER_NETWORK_DIR.is_dir():
    pytest.skip(f"the paper's network folder {PAPER_NETWORK_DIR} is absent", allow_module_level=True)

G = 9.80665
FLIGHT4 = PAPER_NETWORK_DIR.parents[1] / "data" / "qdrone-real" / "syt-flight4.csv"
VARIANTS: tuple[Variant, ...] = ("deployed", "intended")


@pytest.fixture(scope="module")
def weights() -> PaperWeights:
    return PaperWeights.load(PAPER_NETWORK_DIR)


def rest(n: int, e_z: np.ndarray | float = 0.0) -> list[np.ndarray]:
    """time_us and the seven inputs of a level drone at rest for n samples at 1 kHz."""
    z = np.zeros(n)
    return [np.arange(n) * 1000, z + e_z, z, z, z - G, z, z, z]


def flight(path: Path, n: int | None = None) -> list[np.ndarray]:
    """time_us and the seven inputs of a qdrone-real CSV (first n rows)."""
    a = np.loadtxt(path, delimiter=",", skiprows=1, max_rows=n)
    return [np.round(a[:, 0] * 1e6).astype(np.int64), *(a[:, k] for k in range(1, 8))]


def test_weights_load_with_the_readme_shapes(weights: PaperWeights) -> None:
    assert weights.lstm1.W.shape == (2, 800) and weights.lstm1.U.shape == (200, 800)
    assert weights.lstm2.W.shape == (200, 400) and weights.lstm2.U.shape == (100, 400)
    assert weights.dense1_W.shape == (100, 50) and weights.dense1_b.shape == (50,)
    assert weights.dense2_W.shape == (50, 1) and weights.dense2_b.shape == (1,)
    assert weights.lstm1.W.dtype == np.float32
    # gates concatenated i, f, c, o: the forget biases sit near 1, the others near 0
    for layer, n in ((weights.lstm1, 200), (weights.lstm2, 100)):
        means = layer.b.reshape(4, n).mean(axis=1)
        assert means[1] > 0.5 and np.all(np.abs(means[[0, 2, 3]]) < 0.2)
    assert weights.e_z_range == pytest.approx((-1.01368, 0.48902), abs=1e-5)
    assert weights.norm_range == pytest.approx((1.94e-4, 33.5694), abs=1e-5)


def test_a_step_is_model_classify_m_transcribed(weights: PaperWeights) -> None:
    # model_classify.m and lstm_layer.m line by line in float64, from the .mat itself
    mat = scipy.io.loadmat(PAPER_NETWORK_DIR / "drone_handover_model.mat")

    def field(layer: str, key: str) -> np.ndarray:
        return np.asarray(mat[layer][0, 0][key], dtype=np.float64)

    def sigmoid(x: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-x))

    def lstm_layer(x: np.ndarray, h: np.ndarray, c: np.ndarray, L: str) -> tuple[np.ndarray, np.ndarray]:
        def gate(g: str) -> np.ndarray:
            return x @ field(L, f"W_{g}") + h @ field(L, f"U_{g}") + field(L, f"b_{g}")

        f, i, c_hat, o = sigmoid(gate("f")), sigmoid(gate("i")), np.tanh(gate("c")), sigmoid(gate("o"))
        c = c * f + i * c_hat
        return c, o * np.tanh(c)

    rng = np.random.default_rng(7)  # the detector's start state: h = 0, c uniform [0, 0.01)
    c1 = rng.uniform(0, 0.01, (1, 200)).astype(np.float32)
    c3 = rng.uniform(0, 0.01, (1, 100)).astype(np.float32)
    h1, h3 = np.zeros((1, 200)), np.zeros((1, 100))
    det = PaperDetector(weights, seed=7)
    for x in np.random.default_rng(1).uniform(-1, 0.5, (300, 1, 2)):
        c1, h1 = lstm_layer(x, h1, c1, "Layer_01")
        c3, h3 = lstm_layer(h1, h3, c3, "Layer_03")
        d5 = np.maximum(h3 @ field("Layer_05", "W") + field("Layer_05", "b"), 0)
        p = sigmoid(d5 @ field("Layer_06", "W") + field("Layer_06", "b"))[0, 0]
        assert det.step(x[0, 0], x[0, 1]) == pytest.approx(p, abs=1e-6)

def broken_copy(tmp_path: Path, how: str) -> tuple[Path, str, str]:
    """A copy of the network folder broken one way: (folder, the file to name, words to expect)."""
    folder = tmp_path / "network"
    shutil.copytree(PAPER_NETWORK_DIR, folder)
    for f in folder.iterdir():
        f.chmod(0o644)
    model, scaling = folder / "drone_handover_model.mat", folder / "Scaling.mat"
    if how == "missing scaling":
        scaling.unlink()
        return folder, "Scaling.mat", "missing"
    if how == "truncated model":
        model.write_bytes(model.read_bytes()[:5000])
        return folder, "drone_handover_model.mat", "not a readable MAT file"
    if how == "garbage scaling":
        scaling.write_bytes(b"not a mat file at all" * 20)
        return folder, "Scaling.mat", "not a readable MAT file"
    mat = scipy.io.loadmat(model)
    layer = {k: mat["Layer_01"][0, 0][k] for k in mat["Layer_01"].dtype.names}
    if how == "field missing":
        del layer["W_o"]
        words = "Layer_01 has no field W_o"
    else:  # a layer of the wrong width
        layer["U_f"] = layer["U_f"][:, :199]
        words = "Layer_01.U_f is (200, 199), expected a 200×200"
    mat["Layer_01"] = layer
    scipy.io.savemat(model, {k: v for k, v in mat.items() if not k.startswith("__")})
    return folder, "drone_handover_model.mat", words


@pytest.mark.parametrize(
    "how", ["missing scaling", "truncated model", "garbage scaling", "field missing", "wrong shape"]
)
def test_a_broken_weights_folder_raises_model_error_naming_the_file(tmp_path: Path, how: str) -> None:
    folder, name, words = broken_copy(tmp_path, how)
    with pytest.raises(ModelError) as caught:
        PaperWeights.load(folder)
    assert Path(caught.value.path) == folder / name
    assert words in str(caught.value)


def test_a_missing_folder_raises_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no such folder"):
        PaperWeights.load(tmp_path / "nowhere")


def fires(p: list[float]) -> list[int]:
    """The indexes at which a fresh filter fires on 1 kHz probabilities p."""
    f = PaperFilter()
    return [k for k, pk in enumerate(p) if f.update(pk > 0.5)]


def test_the_filter_fires_on_the_51st_positive_sample() -> None:
    assert fires([0.9] * 50 + [0.0] * 100) == []
    assert fires([0.9] * 51) == [50]
    assert fires([0.5] * 200) == []  # P = 0.5 is not positive


def test_a_gap_shorter_than_50_zeros_keeps_the_count() -> None:
    assert fires([0.9] * 30 + [0.1] * 49 + [0.9] * 21) == [30 + 49 + 20]


def test_a_gap_of_50_zeros_forgets_the_count() -> None:
    p = [0.9] * 30 + [0.1] * 50 + [0.9] * 51
    assert fires(p) == [30 + 50 + 50]


def test_the_filter_releases_after_50_zeros_and_fires_again_on_a_new_run() -> None:
    first = [0.9] * 60 + [0.1] * 49 + [0.9] * 60  # a short gap: still the same firing
    assert fires(first) == [50]
    again = first + [0.1] * 50 + [0.9] * 51
    assert fires(again) == [50, len(first) + 50 + 50]


def test_a_level_drone_at_rest_has_no_horizontal_norm() -> None:
    e_z, norm = paper_features([0.03], [0.0], [0.0], [-G], [0.0], [0.0], [1.2])
    assert e_z[0] == 0.03  # same sign as the paper's z_cmd − z
    assert norm[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("roll", "pitch"), [(0.1, 0.0), (0.0, 0.1), (-0.2, 0.0)])
def test_a_tilted_drone_at_rest_has_no_horizontal_norm(roll: float, pitch: float) -> None:
    # the specific force at rest in FRD: −g times the body components of NED down
    f = -G * np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
    _, norm = paper_features([0.0], [f[0]], [f[1]], [f[2]], [roll], [pitch], [0.0])
    assert norm[0] == pytest.approx(0.0, abs=1e-12)


def test_r_b2i_leaves_a_little_of_roll_and_pitch_together() -> None:
    # Rx·Ry applied to g·(−sθ, sφcθ, cφcθ) (hand-derived; a proper rotation would give 0)
    r = p = 0.1
    f = -G * np.array([-math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p)])
    _, norm = paper_features([0.0], [f[0]], [f[1]], [f[2]], [r], [p], [0.0])
    ix = G * math.sin(p) * math.cos(p) * (math.cos(r) - 1)
    iy = G * math.sin(r) * (math.cos(r) * math.cos(p) * (1 - math.cos(p)) - math.sin(p) ** 2)
    assert norm[0] == pytest.approx(math.hypot(ix, iy), rel=1e-9)
    assert 0.006 < norm[0] < 0.008


def test_r_b2i_turns_tilt_into_a_norm_when_the_drone_is_yawed() -> None:
    # Rz(yaw) acts first, on the body vector: rolled 0.1 rad and yawed 90°, a drone at rest
    # reads g·sin φ·sqrt(1 + cos² φ), as R_B2I.m computes it
    r, y = 0.1, math.pi / 2
    _, norm = paper_features([0.0], [0.0], [-G * math.sin(r)], [-G * math.cos(r)], [r], [0.0], [y])
    assert norm[0] == pytest.approx(G * math.sin(r) * math.sqrt(1 + math.cos(r) ** 2), rel=1e-9)


def test_a_horizontal_push_on_a_level_drone_is_its_force() -> None:
    _, norm = paper_features([0.0], [0.6], [-0.8], [-G], [0.0], [0.0], [0.3])
    assert norm[0] == pytest.approx(1.0, rel=1e-12)


def scaled(x: np.ndarray, lo_hi: tuple[float, float]) -> list[float]:
    lo, hi = lo_hi
    return ((x - lo) / (hi - lo) * 2.0 - 1.0).tolist()


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_buffer_means_what_the_readme_says(weights: PaperWeights, variant: Variant) -> None:
    # a ramp in e_z: the deployed step j averages sample 0 with samples 4j+1..4j+4
    n = 203
    inputs = rest(n, e_z=np.linspace(-0.1, 0.3, n))
    _, p = PaperDetector(weights, variant).push(*inputs)
    ez = scaled(inputs[1], weights.e_z_range)
    nz = scaled(np.zeros(n), weights.norm_range)
    if variant == "deployed":
        windows = [[0, *range(4 * j + 1, 4 * j + 5)] for j in range((n - 1) // 4)]
    else:
        windows = [list(range(5 * j, 5 * j + 5)) for j in range(n // 5)]
    ref = PaperDetector(weights, variant)
    expected = [ref.step(sum(ez[k] for k in w) / 5, sum(nz[k] for k in w) / 5) for w in windows]
    assert len(p) == len(windows)
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-6)
    if variant == "deployed":  # the first sample matters: the last five samples give another P
        plain = PaperDetector(weights, variant)
        last5 = [range(4 * j, 4 * j + 5) for j in range(len(windows))]
        other = [plain.step(sum(ez[k] for k in w) / 5, nz[0]) for w in last5]
        assert np.max(np.abs(np.asarray(other) - p)) > 1e-3


def test_the_deployed_buffer_keeps_the_first_sample_ever_seen(weights: PaperWeights) -> None:
    # two rests alike but for sample 0 (50 cm low): in "deployed" the steps never agree again
    a, b = rest(400, e_z=0.0), rest(400, e_z=0.0)
    b[1][0] = 0.5
    det_a, det_b = PaperDetector(weights, "deployed", seed=3), PaperDetector(weights, "deployed", seed=3)
    det_a.push(*a)
    det_b.push(*b)  # the recurrent states differ now too; feed both the same long tail
    tail = [x[400:] for x in rest(1000, e_z=0.0)]
    _, pa = det_a.push(*tail)
    _, pb = det_b.push(*tail)
    ia, ib = PaperDetector(weights, "intended", seed=3), PaperDetector(weights, "intended", seed=3)
    ia.push(*a)
    ib.push(*b)
    _, qa = ia.push(*tail)
    _, qb = ib.push(*tail)
    # intended forgets sample 0 with its state; deployed keeps a fifth of it in every input
    assert np.min(np.abs(pa - pb)[-50:]) > 10 * np.max(np.abs(qa - qb)[-50:])


@pytest.mark.parametrize("variant", VARIANTS)
def test_streaming_in_random_chunks_equals_one_call(weights: PaperWeights, variant: Variant) -> None:
    if FLIGHT4.is_file():
        inputs = flight(FLIGHT4, 3000)
    else:
        inputs = rest(3000, e_z=np.r_[np.zeros(1000), np.full(2000, 0.1)])
    inputs[5][[7, 8, 1234]] = np.nan  # no telemetry for three samples
    whole_fired, whole_p = detect(weights, *inputs, variant=variant, seed=5)
    assert whole_fired  # the chunking below has a firing to keep
    rng = np.random.default_rng(0)
    det = PaperDetector(weights, variant, seed=5)
    fired: list[int] = []
    probs: list[np.ndarray] = []
    start = 0
    while start < len(inputs[0]):
        stop = start + int(rng.integers(1, 40))
        f, p = det.push(*(x[start:stop] for x in inputs))
        fired += f
        probs.append(p)
        start = stop
    assert fired == whole_fired
    assert np.array_equal(np.concatenate(probs), whole_p)


def test_nan_samples_are_skipped(weights: PaperWeights) -> None:
    inputs = rest(800, e_z=np.r_[np.zeros(200), np.full(600, 0.1)])
    holes = np.zeros(800, bool)
    holes[[0, 3, 50, 51, 52, 400]] = True
    with_nan = [x.copy() for x in inputs]
    with_nan[1][[0, 50, 52]] = np.nan  # e_z
    with_nan[7][[3, 51, 400]] = np.nan  # yaw
    fired, p = detect(weights, *with_nan)
    fired_kept, p_kept = detect(weights, *(x[~holes] for x in inputs))
    assert fired == fired_kept and np.array_equal(p, p_kept)


def test_reset_starts_over(weights: PaperWeights) -> None:
    inputs = rest(500, e_z=0.08)
    det = PaperDetector(weights, seed=2)
    first = det.push(*inputs)
    det.push(*inputs)
    det.reset()
    again = det.push(*inputs)
    assert first[0] == again[0] and np.array_equal(first[1], again[1])


@pytest.mark.parametrize("variant", VARIANTS)
def test_detections_are_the_filter_over_the_held_probabilities(
    weights: PaperWeights, variant: Variant
) -> None:
    inputs = rest(3000, e_z=np.r_[np.zeros(1000), np.full(2000, 0.1)])
    fired, p = detect(weights, *inputs, variant=variant)
    every, first = (4, 4) if variant == "deployed" else (5, 4)
    held = np.zeros(3000)
    for j, pj in enumerate(p):
        held[first + every * j :] = pj
    assert fired == [int(inputs[0][k]) for k in fires(held.tolist())]
    assert fired  # 10 cm below the reference reads as a down pull


@pytest.mark.skipif(not FLIGHT4.is_file(), reason=f"{FLIGHT4} is absent")
@pytest.mark.parametrize("variant", VARIANTS)
def test_a_real_hover_with_pushes_runs_through(weights: PaperWeights, variant: Variant) -> None:
    inputs = flight(FLIGHT4)
    n = len(inputs[0])
    fired, p = detect(weights, *inputs, variant=variant)
    assert len(p) == (1 + (n - 5) // 4 if variant == "deployed" else n // 5)
    assert np.all(np.isfinite(p)) and p.min() >= 0.0 and p.max() <= 1.0
    assert all(int(inputs[0][0]) <= t <= int(inputs[0][-1]) for t in fired)
    print(f"{FLIGHT4.name} {variant}: {len(fired)} firings at {[t / 1e6 for t in fired]} s")


def test_firings_in_the_warm_up_are_left_out_and_later_ones_kept(weights: PaperWeights) -> None:
    # 10 cm below the reference from the first sample, back for 2.5 s, down again
    inputs = rest(6000, e_z=np.r_[np.full(1000, 0.1), np.zeros(2500), np.full(2500, 0.1)])
    t0 = int(inputs[0][0])
    cold, _ = detect(weights, *inputs)
    assert cold[0] < t0 + 1_000_000 < cold[-1]
    det = PaperDetector(weights, warm_s=1.0)
    warm = [t for a in range(0, 6000, 700) for t in det.push(*(x[a:a + 700] for x in inputs))[0]]
    assert warm == [t for t in cold if t >= t0 + 1_000_000]
    with pytest.raises(ValueError, match="warm_s"):
        PaperDetector(weights, warm_s=-1.0)
