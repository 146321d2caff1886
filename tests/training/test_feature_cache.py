"""The frozen-backbone path: cached maps give what the image path gives, and the APR trains on them."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.ms_transformer import MSTransformer  # noqa: E402
from training.datasets import FrameImages, load_dataset  # noqa: E402
from training.feature_cache import CACHE_DTYPE, backbone_features, batch_maps, epoch_views  # noqa: E402
from training.profiles import SMOKE  # noqa: E402

BOTH = ("reduction_4", "reduction_3")


@pytest.fixture
def apr():
    torch.manual_seed(0)
    return MSTransformer.build(SMOKE.apr.model_config(2)).eval()


def test_cached_maps_give_the_latents_of_the_augmented_images(apr, tiny_dataset, tmp_path):
    _, train, _ = load_dataset(tiny_dataset)
    images = FrameImages(tiny_dataset, train.labels, SMOKE.image, seed=5)
    maps = backbone_features(tmp_path, apr, images, views=2, batch_size=8, names=BOTH)
    assert {name: m.shape[:2] for name, m in maps.items()} == {"reduction_3": (2, len(train)),
                                                              "reduction_4": (2, len(train))}
    assert all(m.dtype == CACHE_DTYPE for m in maps.values())
    rows = np.array([3, 0, 7])
    views = np.zeros(len(train), dtype=np.int64)
    views[rows] = [1, 0, 1]
    with torch.no_grad():
        cached = apr.encode_maps(batch_maps(maps, views, rows))
        for i, (row, view) in enumerate(zip(rows, views[rows])):
            direct = apr.encode(images.train_batch(np.array([row]), epoch=int(view)))
            torch.testing.assert_close(cached.latent_x_all[i:i + 1], direct.latent_x_all, atol=2e-2, rtol=2e-2)
            torch.testing.assert_close(cached.latent_q_all[i:i + 1], direct.latent_q_all, atol=2e-2, rtol=2e-2)
    # the two views are different augmentations, and a second call reads the cache file
    assert not torch.equal(maps["reduction_4"][0], maps["reduction_4"][1])
    again = backbone_features(tmp_path, apr, images, views=2, batch_size=8, names=BOTH)
    assert torch.equal(again["reduction_3"], maps["reduction_3"])
    assert (tmp_path / "cache" / "backbone_train.pt").is_file()


def test_a_cache_of_the_orientation_map_alone_holds_what_the_full_cache_does(apr, tiny_dataset, tmp_path):
    _, train, _ = load_dataset(tiny_dataset)
    images = FrameImages(tiny_dataset, train.labels, SMOKE.image, seed=5)
    full = backbone_features(tmp_path / "full", apr, images, views=2, batch_size=8, names=BOTH)
    alone = backbone_features(tmp_path / "alone", apr, images, views=2, batch_size=8, names=("reduction_3",))
    assert set(alone) == {"reduction_3"}
    assert torch.equal(alone["reduction_3"], full["reduction_3"])
    # the key names the maps: a cache of one map is not read as a cache of both
    both = backbone_features(tmp_path / "alone", apr, images, views=2, batch_size=8, names=BOTH)
    assert set(both) == {"reduction_3", "reduction_4"}


def test_cache_is_recomputed_when_the_backbone_changes(apr, tiny_dataset, tmp_path):
    _, train, _ = load_dataset(tiny_dataset)
    images = FrameImages(tiny_dataset, train.labels, SMOKE.image)
    first = backbone_features(tmp_path, apr, images, views=1, batch_size=8, names=BOTH)
    with torch.no_grad():
        apr.backbone.stem[0].weight.mul_(0.5)
    second = backbone_features(tmp_path, apr, images, views=1, batch_size=8, names=BOTH)
    assert not torch.equal(first["reduction_4"], second["reduction_4"])


def test_epoch_views_are_seeded_and_cover_every_view():
    a, b = epoch_views(0, 3, 1000, 4), epoch_views(0, 3, 1000, 4)
    np.testing.assert_array_equal(a, b)
    assert set(a.tolist()) == {0, 1, 2, 3}
    assert not np.array_equal(a, epoch_views(0, 4, 1000, 4))


def test_frozen_backbone_is_not_trained(smoke_run):
    from training.checkpoint import load_checkpoint

    state = load_checkpoint(smoke_run / "apr.pt")["state_dict"]
    fresh = MSTransformer.build(SMOKE.apr.model_config(2)).state_dict()
    backbone = [k for k in state if k.startswith("backbone.")]
    assert backbone and all(torch.equal(state[k], fresh[k]) for k in backbone)  # batch-norm statistics too
    assert not torch.equal(state["branch_t.input_proj.weight"], fresh["branch_t.input_proj.weight"])


def test_tune_last_trains_only_the_stages_past_the_orientation_map(tiny_dataset, tmp_path):
    """Also when the backbone cache already exists (read from the file, as a second rank or a rerun
    does, so nothing in the process puts the backbone in eval mode on the way)."""
    import dataclasses
    import shutil

    from training import train_apr
    from training.checkpoint import load_checkpoint

    profile = dataclasses.replace(SMOKE, apr=dataclasses.replace(SMOKE.apr, backbone="tune_last"))
    first = train_apr.main(profile, tiny_dataset, tmp_path / "run")
    (tmp_path / "rerun").mkdir()
    shutil.copytree(tmp_path / "run" / "cache", tmp_path / "rerun" / "cache")
    rerun = train_apr.main(profile, tiny_dataset, tmp_path / "rerun")
    fresh = MSTransformer.build(SMOKE.apr.model_config(2)).state_dict()
    tuned = ("backbone.stages.3.", "backbone.stages.4.")  # reduction_3 is the output of stages.2
    for path in (first, rerun):
        state = load_checkpoint(path)["state_dict"]
        changed = {k for k in state if k.startswith("backbone.") and not torch.equal(state[k], fresh[k])}
        assert changed and all(k.startswith(tuned) for k in changed)
        assert not any("running" in k or "num_batches_tracked" in k for k in changed)
        assert any(k.startswith("backbone.stages.3.") for k in changed) and any(
            k.startswith("backbone.stages.4.") for k in changed)
