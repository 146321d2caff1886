"""refine_step and the APR's encode + pose_all export with torch.onnx (dynamo) and match eager in onnxruntime.

Exported once with a batch of 2, checked on other batch sizes, poses and scenes.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from models import pose_torch  # noqa: E402
from models.ms_transformer import MSTransformer  # noqa: E402
from models.pae_rpr import PAERPR, PAERPRConfig  # noqa: E402
from models.pose_autoencoder import PAEConfig, PoseAutoEncoder  # noqa: E402
from tests.models.conftest import IMAGE_SIZE, NUM_SCENES  # noqa: E402

ONNX_ATOL = 1e-4
pytestmark = [
    # All inputs share one batch dimension; the exporter notes it keeps a single name for them.
    pytest.mark.filterwarnings("ignore:# The axis name:UserWarning"),
    # torch 2.13's exporter trips its own pytree deprecation (raised from copyreg, outside the torch.* filter).
    pytest.mark.filterwarnings(r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning"),
]


class _RefineStep(torch.nn.Module):
    def __init__(self, rpr: PAERPR):
        super().__init__()
        self.rpr = rpr

    def forward(self, latent_x, latent_q, pose, scene):
        return self.rpr.refine_step_with_relative(latent_x, latent_q, pose, scene)


class _APR(torch.nn.Module):
    def __init__(self, apr: MSTransformer):
        super().__init__()
        self.apr = apr

    def forward(self, image):
        latents = self.apr.encode(image)
        return latents.scene_logp, self.apr.pose_all(latents), latents.latent_x_all, latents.latent_q_all


def _export(module, args, input_names, output_names, path):
    batch = torch.export.Dim("batch")
    program = torch.onnx.export(
        module.eval(), args, dynamo=True, dynamic_shapes=tuple({0: batch} for _ in args),
        input_names=input_names, output_names=output_names, verbose=False,
    )
    program.save(str(path))
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _refine_inputs(b, seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, 4, generator=g)
    pose = torch.cat([torch.randn(b, 3, generator=g), q], 1)  # raw q: refine_step normalises it
    return torch.randn(b, 256, generator=g), torch.randn(b, 256, generator=g), pose, torch.arange(b) % NUM_SCENES


def test_refine_step_onnx_matches_eager(tmp_path):
    torch.manual_seed(0)
    graph = _RefineStep(PAERPR(PAERPRConfig(), PoseAutoEncoder(PAEConfig(NUM_SCENES))))
    names = ["latent_x", "latent_q", "pose", "scene"]
    session = _export(graph, _refine_inputs(2, 0), names, ["refined_pose", "rel_pose"], tmp_path / "refine_step.onnx")
    for b, seed in [(1, 1), (5, 2)]:
        args = _refine_inputs(b, seed)
        got = session.run(None, {n: a.numpy() for n, a in zip(names, args)})
        with torch.no_grad():
            expected = graph(*args)
        for g, e in zip(got, expected):
            np.testing.assert_allclose(g, e.numpy(), atol=ONNX_ATOL, rtol=0)
        assert np.all(got[0][:, 3] >= 0)


def test_apr_encode_and_pose_all_onnx_match_eager(tmp_path, tiny_apr_config):
    torch.manual_seed(0)
    graph = _APR(MSTransformer(tiny_apr_config))
    g = torch.Generator().manual_seed(0)
    example = torch.randn(2, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g)
    outputs = ["scene_logp", "pose_all", "latent_x_all", "latent_q_all"]
    session = _export(graph, (example,), ["image"], outputs, tmp_path / "apr.onnx")
    images = torch.randn(3, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g)
    got = session.run(None, {"image": images.numpy()})
    with torch.no_grad():
        expected = graph(images)
    assert [o.shape for o in got] == [(3, NUM_SCENES), (3, NUM_SCENES, 7), (3, NUM_SCENES, 256), (3, NUM_SCENES, 256)]
    for g_out, e in zip(got, expected):
        np.testing.assert_allclose(g_out, e.numpy(), atol=ONNX_ATOL, rtol=0)
    # The exported poses decode through pose math like the eager ones.
    q_onnx = pose_torch.normalize_quat(torch.from_numpy(got[1][..., 3:]))
    torch.testing.assert_close(q_onnx, pose_torch.normalize_quat(expected[1][..., 3:]), atol=ONNX_ATOL, rtol=0)
