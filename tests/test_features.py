"""Feature extractors: bf16 close to fp32, cached weights found or a clear error, penultimate
layers of torchvision models, and the weight-free hog / pixels features."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import torchvision

from lar_cli.core.errors import LarError
from lar_cli.data.features import (
    HogExtractor,
    PixelExtractor,
    TorchExtractor,
    build_extractor,
    colour_histograms,
    cpu_flags,
    resolve_precision,
)


@pytest.fixture(scope="module")
def views() -> np.ndarray:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, size=(4, 8, 8, 3), dtype=np.uint8)
    return np.repeat(np.repeat(base, 8, axis=1), 8, axis=2)  # blocky 64 x 64 images


@pytest.fixture(scope="module")
def googlenet_state(tmp_path_factory):
    """A googlenet state dict in torchvision's file layout (auxiliary heads included)."""
    torch.manual_seed(1)
    model = torchvision.models.googlenet(weights=None, aux_logits=True, transform_input=True, init_weights=False)
    path = tmp_path_factory.mktemp("w") / "my_googlenet.pth"
    torch.save(model.state_dict(), path)
    return path, model


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def test_bf16_features_close_to_fp32(views):
    fp32 = TorchExtractor("googlenet", weights="random", precision="fp32", seed=3)
    bf16 = TorchExtractor("googlenet", weights="random", precision="bf16", seed=3)
    a, b = fp32(views), bf16(views)
    assert a.shape == (4, 1024) and fp32.dim == 1024
    assert np.abs(a).mean() > 1e-3  # random features must survive float16 storage
    assert _cosine(a, b).min() > 0.99
    assert not np.array_equal(a, b)  # bf16 really ran


def test_weight_file_is_loaded_and_hashed(views, googlenet_state):
    path, reference = googlenet_state
    ext = build_extractor("googlenet", weights=str(path), precision="fp32")
    assert len(ext.weights_sha256) == 64 and ext.weights_label == "my_googlenet.pth"
    reference.aux_logits, reference.aux1, reference.aux2 = False, None, None
    reference.fc = torch.nn.Identity()
    x = torch.from_numpy(views).permute(0, 3, 1, 2).float() / 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    x = (x - mean) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.inference_mode():
        expected = reference.eval()(x).numpy()
    np.testing.assert_allclose(ext(views), expected, rtol=1e-3, atol=1e-4)


def test_missing_weights_offline_say_where_to_put_them(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(LarError, match=r"googlenet-1378be20\.pth in .*checkpoints.*--weights"):
        build_extractor("googlenet", offline=True)


def test_cached_weights_with_a_wrong_hash_are_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    (tmp_path / "hub" / "checkpoints" / "googlenet-1378be20.pth").write_bytes(b"truncated")
    with pytest.raises(LarError, match="googlenet-1378be20.pth: sha256 .* does not match"):
        build_extractor("googlenet")


def test_wrong_weight_file_names_the_file(tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"foo": torch.zeros(2)}, path)
    with pytest.raises(LarError, match=r"other\.pth: does not hold googlenet weights"):
        build_extractor("googlenet", weights=str(path))
    with pytest.raises(LarError, match="weight file not found"):
        build_extractor("googlenet", weights=str(tmp_path / "nope.pth"))


def test_other_torchvision_models_give_their_penultimate_layer(views):
    ext = build_extractor("resnet18", weights="random", precision="fp32")
    assert ext.dim == 512 and ext(views[:2]).shape == (2, 512)
    with pytest.raises(LarError, match="unknown backbone 'nonet'"):
        build_extractor("nonet", weights="random")


def test_precision_choice(tmp_path, monkeypatch):
    from lar_cli.data.features import torch_cnn  # resolve_precision looks cpu_flags up there

    avx512 = "flags\t\t: fpu sse2 avx2 avx512f avx512dq avx512bw avx512vl\n"
    for flags, expected in ((avx512, "fp32"), (avx512.replace("avx512vl", "avx512vl avx512_bf16"), "bf16")):
        (tmp_path / "cpuinfo").write_text("processor\t: 0\n" + flags)
        monkeypatch.setattr(torch_cnn, "cpu_flags", lambda path=tmp_path / "cpuinfo": cpu_flags(path))
        assert resolve_precision("auto", "cpu") == expected, flags  # AVX-512 alone emulates bf16: slower
    assert cpu_flags(tmp_path / "missing") == set()
    assert resolve_precision("fp32", "cpu") == "fp32"
    with pytest.raises(LarError, match="unknown precision"):
        resolve_precision("fp8", "cpu")


def test_colour_histograms_count_the_right_bins():
    img = np.zeros((2, 4, 4, 3), np.uint8)
    img[0, ..., 0] = 255  # pure red
    img[1, :2] = 255  # half white, half black
    hist = colour_histograms(img)
    assert hist.shape == (2, 64)
    np.testing.assert_allclose(hist.sum(1), 1.0)
    assert hist[0, 3 * 16] == 1.0
    assert hist[1, 0] == hist[1, 63] == 0.5


def test_hog_sees_edge_orientation_and_pickles(views):
    ext = HogExtractor()
    vertical = np.zeros((1, 64, 64, 3), np.uint8)
    vertical[:, :, 32:] = 200
    horizontal = vertical.transpose(0, 2, 1, 3).copy()
    fv, fh = ext(vertical), ext(horizontal)
    assert fv.shape == (1, ext.dim) == (1, 388)
    np.testing.assert_array_equal(fv[:, 324:], fh[:, 324:])  # same colours ...
    assert np.abs(fv[:, :324] - fh[:, :324]).sum() > 1.0  # ... different gradients
    clone = pickle.loads(pickle.dumps(ext))
    np.testing.assert_array_equal(clone(views), ext(views))
    assert ext(views[:, :32, :32]).shape == (4, 388)  # any view size


def test_pixels_are_the_shrunk_view():
    img = np.full((1, 32, 32, 3), (255, 0, 51), np.uint8)
    feat = PixelExtractor()(img)
    assert feat.shape == (1, 192)
    expected = np.broadcast_to([1.0, 0.0, 0.2], (8, 8, 3))
    np.testing.assert_allclose(feat.reshape(8, 8, 3), expected, atol=1e-6)
    with pytest.raises(LarError, match="uses no weights"):
        build_extractor("hog", weights="x.pth")
