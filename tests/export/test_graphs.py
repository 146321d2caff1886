"""Each bundle graph, exported by the product's ``export_graph`` from ``build_graphs``' wrappers of
untrained tiny models, matches its eager module under onnxruntime at batch sizes it was not traced with.

Traced with a batch of 2, checked at 1 and 5; the refined quaternion keeps w >= 0.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxscript")

from export.export_bundle import export_graph  # noqa: E402
from export.graphs import build_graphs  # noqa: E402
from larpose.bundle import graph_io  # noqa: E402
from larpose.sessions import cpu_session  # noqa: E402
from models.ms_transformer import MSTransformer, MSTransformerConfig  # noqa: E402
from models.pae_rpr import PAERPR, PAERPRConfig  # noqa: E402
from models.pose_autoencoder import PAEConfig, PoseAutoEncoder  # noqa: E402

ONNX_ATOL = 1e-4
SCENES, SIZE = 3, 64


def _inputs(apr: MSTransformer, b: int, seed: int) -> dict[str, tuple[torch.Tensor, ...]]:
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(b, 3, SIZE, SIZE, generator=g)
    pose = torch.cat([torch.randn(b, 3, generator=g), torch.randn(b, 4, generator=g)], 1)  # raw q: normalised inside
    with torch.no_grad():
        latents = apr.encode(image)
    scene = torch.arange(b) % SCENES
    rows = torch.arange(b)
    return {"apr": (image,), "refine_step": (latents.latent_x_all[rows, scene], latents.latent_q_all[rows, scene],
                                             pose, scene)}


@pytest.mark.parametrize("name,residual", [("apr", False), ("refine_step", False), ("refine_step", True)],
                         ids=["apr", "refine_step", "refine_step-translation_residual"])
def test_exported_graph_matches_eager_at_other_batch_sizes(name, residual, tmp_path):
    torch.manual_seed(0)
    config = MSTransformerConfig.cpu(SCENES, pretrained_backbone=False, enc_layers_t=1, dec_layers_t=1,
                                     enc_layers_rot=1, dec_layers_rot=1)
    apr = MSTransformer(config).eval()
    rpr = PAERPR(PAERPRConfig(num_layers=1, translation_residual=residual), PoseAutoEncoder(PAEConfig(SCENES))).eval()
    if residual:  # past the zero init, so the gate, the correction and the APR head all reach the output
        torch.nn.init.normal_(rpr.offset_gate.weight, std=0.1)
        torch.nn.init.normal_(rpr.rel_regressor_x.fc_o.weight, std=0.02)
    module = build_graphs(apr, rpr)[name]
    path = export_graph(module, name, _inputs(apr, 2, 0)[name], tmp_path / f"{name}.onnx", "shared")
    session = cpu_session(path, threads=1)
    input_names, output_names = graph_io("shared")[name]
    for b, seed in [(1, 1), (5, 2)]:
        args = _inputs(apr, b, seed)[name]
        got = session.run(list(output_names), {n: a.numpy() for n, a in zip(input_names, args)})
        with torch.no_grad():
            expected = module(*args)
        for g_out, e in zip(got, expected):
            np.testing.assert_allclose(g_out, e.numpy(), atol=ONNX_ATOL, rtol=0)
        if name == "refine_step":
            assert np.all(got[0][:, 3] >= 0)
        else:
            assert [o.shape for o in got] == [(b, SCENES), (b, SCENES, 7), (b, SCENES, 256), (b, SCENES, 256)]
