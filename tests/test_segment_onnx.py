"""The ONNX segmenter, end to end, with tiny models built here (onnx.helper).

The models are 1x1 convolutions, so the argmax is a known function of each pixel's
normalised colour: with BGR input order and mean 128 / std 64, a bright blue pixel is
Cityscapes "sky", bright green "vegetation", bright red "car" (dynamic -> void) and a dark
pixel "building" (a constant logit that wins only when all channels are negative, i.e.
only when the mean was subtracted).
"""

import json
import sys

import numpy as np
import pytest
from scipy import ndimage

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper  # noqa: E402

from semvps.camera import Intrinsics  # noqa: E402
from semvps.classes import VOID  # noqa: E402
from semvps.priors import OrientationPrior  # noqa: E402
from semvps.query import QueryError  # noqa: E402
from semvps.segment import OnnxSegmenter, SegmenterUnavailable  # noqa: E402

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)
CS_BUILDING, CS_VEGETATION, CS_SKY, CS_CAR = 2, 8, 10, 13


def conv_model(path, weights, bias, h, w, stride=1):
    """(1, 3, h, w) float -> 1x1 conv (C, 3) + bias, stride s -> (1, C, h/s, w/s) logits."""
    c = weights.shape[0]
    W = helper.make_tensor("W", TensorProto.FLOAT, [c, 3, 1, 1], weights.astype(np.float32).ravel().tolist())
    B = helper.make_tensor("B", TensorProto.FLOAT, [c], bias.astype(np.float32).tolist())
    node = helper.make_node("Conv", ["image", "W", "B"], ["logits"], kernel_shape=[1, 1], strides=[stride, stride])
    oh, ow = (h + stride - 1) // stride, (w + stride - 1) // stride
    graph = helper.make_graph(
        [node], "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, c, oh, ow])],
        initializer=[W, B],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def cityscapes_weights():
    """Model channel order is BGR: channel 0 = blue, 1 = green, 2 = red."""
    Wt = np.zeros((19, 3))
    b = np.full(19, -100.0)
    Wt[CS_SKY, 0] = 1.0
    Wt[CS_VEGETATION, 1] = 1.0
    Wt[CS_CAR, 2] = 1.0
    b[[CS_SKY, CS_VEGETATION, CS_CAR]] = 0.0
    b[CS_BUILDING] = 0.0  # wins when every normalised channel is negative (dark pixels)
    return Wt, b


CONFIG = {"mean": [128, 128, 128], "std": [64, 64, 64], "channel_order": "BGR", "layout": "NCHW",
          "output": "logits", "label_set": "cityscapes"}


def make(tmp_path, h=16, w=16, stride=2, config=None, weights=None, name="seg.onnx"):
    Wt, b = weights or cityscapes_weights()
    m = conv_model(tmp_path / name, Wt, b, h, w, stride)
    cfg = dict(CONFIG, input_size=[h, w], **(config or {}))
    (tmp_path / (name + ".json")).write_text(json.dumps(cfg))
    return m


def quadrant_photo(h=30, w=40):
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2, : w // 2] = (20, 20, 250)  # blue -> sky
    img[: h // 2, w // 2 :] = (20, 250, 20)  # green -> vegetation -> foliage
    img[h // 2 :, : w // 2] = (250, 20, 20)  # red -> car -> void
    img[h // 2 :, w // 2 :] = (10, 10, 10)  # dark -> building -> stone
    return img


def test_whole_path_preprocessing_argmax_upsampling_mapping(tmp_path):
    seg = OnnxSegmenter(make(tmp_path))
    lab = seg.segment(quadrant_photo())
    assert lab.shape == (30, 40) and lab.dtype == np.uint8
    m = 3
    assert (lab[:15 - m, :20 - m] == SKY).all()
    assert (lab[:15 - m, 20 + m :] == FOLIAGE).all()
    assert (lab[15 + m :, :20 - m] == VOID).all()
    assert (lab[15 + m :, 20 + m :] == STONE).all()


def test_channel_order_and_mean_matter(tmp_path):
    """Same model read as RGB / without the mean: the answers change as predicted."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    rgb = OnnxSegmenter(make(tmp_path / "a", config={"channel_order": "RGB"}))
    lab = rgb.segment(quadrant_photo())
    assert lab[2, 2] == VOID  # blue pixel fed as channel 2 ("red" weights) -> car
    nomean = OnnxSegmenter(make(tmp_path / "b", config={"mean": [0, 0, 0]}))
    assert nomean.segment(quadrant_photo())[28, 38] != STONE  # dark pixel no longer all-negative


def test_photo_from_file(tmp_path):
    from PIL import Image

    p = tmp_path / "photo.png"
    Image.fromarray(quadrant_photo()).save(p)
    lab = OnnxSegmenter(make(tmp_path)).segment(p)
    assert lab[2, 2] == SKY and lab[28, 38] == STONE


@pytest.mark.parametrize("in_h,in_w,stride,margin", [(96, 128, 1, 4), (48, 64, 2, 8)])
def test_derectification_brings_labels_back_to_the_photo(tmp_path, in_h, in_w, stride, margin):
    """A per-pixel model commutes with warping: segmenting the rectified photo and
    de-rectifying must give the labels of segmenting the photo directly (away from colour
    boundaries), for a photo taken with pitch and roll."""
    h, w = 96, 128
    seg = OnnxSegmenter(make(tmp_path, h=in_h, w=in_w, stride=stride))
    photo = np.zeros((h, w, 3), np.uint8)
    cols = [(20, 20, 250), (20, 250, 20), (10, 10, 10), (250, 20, 20)]
    for i in range(4):
        for j in range(4):
            photo[i * 24 : (i + 1) * 24, j * 32 : (j + 1) * 32] = cols[(i + j) % 4]
    k = Intrinsics.from_fov(90.0, w, h)
    direct = seg.segment(photo)
    via = seg.segment(photo, rectify_with=(k, 12.0, -8.0))
    assert via.shape == (h, w)
    edges = ndimage.binary_dilation(ndimage.morphological_gradient(direct, size=3) > 0, iterations=margin)
    valid = via != VOID
    cmp = valid & ~edges & (direct != VOID)
    assert cmp.sum() > 0.15 * h * w
    assert (via[cmp] == direct[cmp]).all()
    assert (valid | (direct == VOID)).mean() > 0.95  # the fitted level camera keeps the whole photo
    # with an OrientationPrior instead of two numbers
    via2 = seg.segment(photo, rectify_with=(k, OrientationPrior(0.0, 12.0, -8.0)))
    np.testing.assert_array_equal(via2, via)


def test_output_class_count_must_fit_the_mapping(tmp_path):
    Wt, b = np.eye(5, 3), np.zeros(5)
    with pytest.raises(QueryError) as e:  # static output shape: refused when loading
        OnnxSegmenter(make(tmp_path, weights=(Wt, b)))
    assert "5 classes" in str(e.value) and "19" in str(e.value) and "cityscapes" in str(e.value)


def test_class_count_checked_at_run_time_too(tmp_path):
    """Outputs whose class axis is only known when run are checked on the real output."""
    import onnxruntime as ort

    seg = OnnxSegmenter(make(tmp_path))
    five = make(tmp_path, weights=(np.eye(5, 3), np.zeros(5)), name="five.onnx")
    seg.session = ort.InferenceSession(str(five), providers=["CPUExecutionProvider"])
    with pytest.raises(QueryError, match=r"outputs 5 classes .* has 19"):
        seg.segment(quadrant_photo())


def test_custom_label_set_toml_sidecar(tmp_path):
    Wt = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])  # RGB order: red, green, blue
    m = conv_model(tmp_path / "mine.onnx", Wt, np.zeros(3), 8, 8)
    (tmp_path / "my_labels.toml").write_text(
        'labels = ["red thing", "green thing", "blue thing"]\n'
        '[classes]\n"red thing" = "void"\n"green thing" = "foliage"\n"blue thing" = "sky"\n')
    (tmp_path / "mine.onnx.toml").write_text(
        'input_size = [8, 8]\nscale = 0.00392156862745098\nmean = [0.5, 0.5, 0.5]\nstd = [0.25, 0.25, 0.25]\n'
        'mapping = "my_labels.toml"\n')
    seg = OnnxSegmenter(m)
    lab = seg.segment(quadrant_photo(16, 16))
    assert lab[1, 1] == SKY and lab[1, 14] == FOLIAGE and lab[14, 1] == VOID


def test_config_errors(tmp_path):
    m = conv_model(tmp_path / "m.onnx", *cityscapes_weights(), 16, 16)
    with pytest.raises(QueryError, match=r"m\.onnx\.json"):
        OnnxSegmenter(m)
    cfg = tmp_path / "m.onnx.json"
    for bad, match in [({"input_size": [16, 16]}, "label_set"),
                       ({"input_size": [16], "label_set": "cityscapes"}, "input_size"),
                       ({"input_size": [32, 32], "label_set": "cityscapes"}, r"dimension 2: 16 != 32"),
                       ({"input_size": [16, 16], "label_set": "cityscapes", "layout": "CHW"}, "layout"),
                       ({"input_size": [16, 16], "label_set": "cityscapes", "std": [1, 0, 1]}, "std"),
                       ({"input_size": [16, 16], "label_set": "coco"}, "coco"),
                       ({"input_size": [16, 16], "label_set": "cityscapes", "colour": "x"}, "unknown keys")]:
        cfg.write_text(json.dumps(bad))
        with pytest.raises(QueryError, match=match):
            OnnxSegmenter(m)
    cfg.write_text("{not json")
    with pytest.raises(QueryError, match="not valid JSON"):
        OnnxSegmenter(m)
    with pytest.raises(QueryError, match="does not exist"):
        OnnxSegmenter(tmp_path / "missing.onnx")


def test_missing_onnxruntime_names_the_extra(tmp_path, monkeypatch):
    m = make(tmp_path)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(SegmenterUnavailable) as e:
        OnnxSegmenter(m)
    assert "semvps[onnx]" in str(e.value)
    assert isinstance(e.value, ImportError) and isinstance(e.value, ValueError)
