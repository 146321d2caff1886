"""EfficientNet-Lite0: stage table, feature_info against the real maps, and the ImageNet weights."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.efficientnet_lite import (  # noqa: E402
    IMAGENET_WEIGHTS_MEAN,
    IMAGENET_WEIGHTS_STD,
    NUM_WEIGHT_TENSORS,
    EfficientNetLite0,
    imagenet_weights_path,
    load_imagenet_weights,
    map_imagenet_state_dict,
)

IMAGENET_CAT_IDS = range(281, 286)  # tabby, tiger cat, Persian, Siamese, Egyptian cat


@pytest.fixture(scope="module")
def lite0_imagenet():
    return load_imagenet_weights(EfficientNetLite0()).eval()


def test_feature_info_matches_real_maps():
    model = EfficientNetLite0().eval()
    names = tuple(info["name"] for info in model.feature_info)
    with torch.no_grad():
        maps = model.forward_features(torch.zeros(1, 3, 64, 96), names)
    assert [(i["channels"], i["reduction"]) for i in model.feature_info] == [(16, 2), (24, 4), (40, 8), (112, 16), (1280, 32)]
    for info in model.feature_info:
        assert maps[info["name"]].shape == (1, info["channels"], 64 // info["reduction"], 96 // info["reduction"])
        assert isinstance(model.get_submodule(info["module"]), torch.nn.Module)
    assert model.feature_channels("reduction_3") == 40 and model.feature_channels("reduction_4") == 112


def test_forward_features_stops_at_deepest_requested_map():
    model = EfficientNetLite0().eval()
    calls = []
    model.stages[5].register_forward_hook(lambda *args: calls.append("stage5"))
    with torch.no_grad():
        out = model.forward_features(torch.zeros(1, 3, 64, 64))
    assert set(out) == {"reduction_3", "reduction_4"} and calls == []


def test_truncated_backbone_matches_the_full_one(lite0_imagenet):
    truncated = load_imagenet_weights(EfficientNetLite0(last_feature="reduction_4")).eval()
    assert [i["name"] for i in truncated.feature_info] == ["reduction_1", "reduction_2", "reduction_3", "reduction_4"]
    assert len(truncated.stages) == 5 and truncated.head is None and truncated.classifier is None
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        full_maps = lite0_imagenet.forward_features(x)
        maps = truncated.forward_features(x)
    torch.testing.assert_close(maps["reduction_3"], full_maps["reduction_3"])
    torch.testing.assert_close(maps["reduction_4"], full_maps["reduction_4"])
    with pytest.raises(RuntimeError, match="no classifier"):
        truncated(x)
    with pytest.raises(KeyError, match="reduction_5"):
        truncated.forward_features(x, ("reduction_5",))


def test_rejects_unknown_feature_name():
    with pytest.raises(KeyError, match="reduction_9"):
        EfficientNetLite0().forward_features(torch.zeros(1, 3, 32, 32), ("reduction_9",))


def test_weights_map_one_to_one_in_order():
    source = torch.load(imagenet_weights_path(), weights_only=True)
    model = EfficientNetLite0()
    mapped = map_imagenet_state_dict(source, model)
    pairs = dict(zip(mapped, source))
    assert len(pairs) == NUM_WEIGHT_TENSORS
    assert pairs["stem.conv.weight"] == "_conv_stem.weight"
    assert pairs["stages.0.0.depthwise.conv.weight"] == "_blocks.0._depthwise_conv.weight"
    assert pairs["stages.2.0.expand.bn.running_var"] == "_blocks.3._bn0.running_var"
    assert pairs["stages.4.2.project.conv.weight"] == "_blocks.10._project_conv.weight"
    assert pairs["head.bn.weight"] == "_bn1.weight" and pairs["classifier.bias"] == "_fc.bias"


def test_rejects_weights_of_wrong_shape(tmp_path):
    source = torch.load(imagenet_weights_path(), weights_only=True)
    source["_conv_stem.weight"] = torch.zeros(16, 3, 3, 3)
    path = tmp_path / "bad.pth"
    torch.save(source, path)
    with pytest.raises(ValueError, match="bad.pth.*_conv_stem.weight"):
        load_imagenet_weights(EfficientNetLite0(), str(path))


def _photo_224(rgb: np.ndarray) -> torch.Tensor:
    """Resize the shorter side to 256 (bilinear), centre-crop 224: (1, 3, 224, 224) in 0-1."""
    from PIL import Image

    img = Image.fromarray(rgb)
    w, h = img.size
    scale = 256 / min(w, h)
    img = img.resize((round(w * scale), round(h * scale)), Image.BILINEAR)
    left, top = (img.size[0] - 224) // 2, (img.size[1] - 224) // 2
    crop = np.asarray(img.crop((left, top, left + 224, top + 224)), dtype=np.float32) / 255.0
    return torch.from_numpy(crop).permute(2, 0, 1)[None]


def _normalise(x: torch.Tensor, mean, std) -> torch.Tensor:
    return (x - torch.tensor(mean)[:, None, None]) / torch.tensor(std)[:, None, None]


def test_imagenet_weights_classify_chelsea_as_a_cat(lite0_imagenet):
    skimage_data = pytest.importorskip("skimage.data")
    x = _normalise(_photo_224(skimage_data.chelsea()), IMAGENET_WEIGHTS_MEAN, IMAGENET_WEIGHTS_STD)
    with torch.no_grad():
        prob = lite0_imagenet(x).softmax(-1)[0]
    assert int(prob.argmax()) in IMAGENET_CAT_IDS
    assert float(prob[list(IMAGENET_CAT_IDS)].sum()) > 0.8


def test_convention_weights_expect_mean_std_one_half(lite0_imagenet):
    """The stem BN's running variance is the variance of the stem conv over ImageNet inputs; on a few photos it
    is matched far better under mean/std 0.5 (ratio ~0.7) than under ImageNet mean/std (~3.4, std ~0.226)."""
    skimage_data = pytest.importorskip("skimage.data")
    photos = [skimage_data.chelsea(), skimage_data.coffee(), skimage_data.astronaut(), skimage_data.rocket(),
              skimage_data.stereo_motorcycle()[0]]
    x = torch.cat([_photo_224(p) for p in photos])
    log_ratio = {}
    for name, mean, std in [("half", IMAGENET_WEIGHTS_MEAN, IMAGENET_WEIGHTS_STD),
                            ("imagenet", (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))]:
        with torch.no_grad():
            var = lite0_imagenet.stem.conv(_normalise(x, mean, std)).var(dim=(0, 2, 3))
        log_ratio[name] = abs(float((var / lite0_imagenet.stem.bn.running_var).median().log()))
    assert log_ratio["half"] < 0.6 < 1.0 < log_ratio["imagenet"]


def test_random_init_keeps_activations_alive():
    """Depthwise convs use fan-out per group; a plain fan-out init shrinks the signal to ~1e-9 by stride 32."""
    torch.manual_seed(0)
    model = EfficientNetLite0().eval()
    with torch.no_grad():
        out = model.forward_features(torch.randn(2, 3, 64, 64), ("reduction_5",))["reduction_5"]
    assert 0.1 < float(out.std()) < 10.0


def test_features_from_a_map_continue_the_forward_pass():
    torch.manual_seed(0)
    net = EfficientNetLite0(last_feature="reduction_4").eval()
    maps = net.forward_features(torch.randn(2, 3, 64, 64), ("reduction_2", "reduction_3", "reduction_4"))
    resumed = net.features_from("reduction_2", maps["reduction_2"], ("reduction_3", "reduction_4"))
    for name in ("reduction_3", "reduction_4"):
        torch.testing.assert_close(resumed[name], maps[name], rtol=0, atol=0)
    assert [id(m) for m in net.stages_after("reduction_3")] == [id(net.stages[3]), id(net.stages[4])]
    with pytest.raises(ValueError, match="come before"):
        net.features_from("reduction_3", maps["reduction_3"], ("reduction_2",))
