"""Training profiles: named, frozen recipes for every stage (``smoke``, ``cpu``, ``paper``).

A profile composes one config per stage; model configs that need the dataset's scene count are
built by ``model_config(num_scenes)``. Override with ``dataclasses.replace``; ``asdict`` goes into
every checkpoint as ``train_config``.

- ``smoke``: tiny inputs and a handful of steps; trains every stage on a tiny dataset in about a
  minute (the tests use it).
- ``cpu``: the default bundle's recipe, for its data (the rendered benchmark's 7 scenes x 32
  training walks plus 64 more a scene, 21,504 frames at 320x240) on two cores with ``--nproc 2``
  (about 84 min with bfloat16 steps on a CPU that has them, 86 in float32; one process takes about 1.4x as long).
- ``paper``: the paper's recipe (224 crop from 256, 6/6 layers, batch 8, Adam 1e-4 eps 1e-10
  wd 1e-4, StepLR 10/0.1, 30 epochs; RPR 2 layers on CamNet pairs, its own fine-tuned MS-Transformer).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from models.baselines import ConcatPAERPRConfig, ImageRPRConfig
from models.ms_transformer import MSTransformerConfig
from models.pae_rpr import PAERPRConfig
from models.pose_autoencoder import PAEConfig
from training.pairs import CamNetPairsConfig, Perturbation
from training.transforms import ImageConfig


@dataclass(frozen=True)
class OptimConfig:
    """Adam + StepLR (per epoch), as the reference. max_steps_per_epoch caps an epoch (None: every
    sample once per epoch)."""

    batch_size: int = 8
    epochs: int = 30
    lr: float = 1e-4
    eps: float = 1e-10
    weight_decay: float = 1e-4
    lr_step_epochs: int = 10
    lr_gamma: float = 0.1
    max_steps_per_epoch: int | None = None


@dataclass(frozen=True)
class APRStage:
    """MS-Transformer training: CameraPoseLoss(s_x, s_q) + scene_loss_weight * scene NLL; the GT
    scene selects the latents that are decoded.

    backbone: "finetune" trains the Lite0 with the rest (the reference); "frozen" keeps its ImageNet
    weights and trains on its cached maps of `feature_views` augmented versions of every training
    frame (training.feature_cache); "tune_last" is "frozen" except for the layers between the
    orientation map and the position map (Lite0 stages 3-4, /16), which are trained on the cached
    orientation maps. Frozen batch-norm statistics throughout. rot_pool: MSTransformerConfig.rot_pool.
    precision: "bfloat16" runs the training forward under CPU autocast (matrix products and convolutions in
    bfloat16, the loss and the weights in float32); "auto" is "bfloat16" on a CPU that computes it natively
    (AVX512-BF16 or AMX; ``training.loop.autocast_dtype``) and "float32" elsewhere, where bfloat16 is emulated
    and an APR step took 13x as long; evaluation and export stay float32."""

    optim: OptimConfig = OptimConfig()
    layers: int = 6  # encoder and decoder layers of both branches
    dropout: float = 0.1
    pretrained_backbone: bool = True
    backbone: Literal["finetune", "frozen", "tune_last"] = "finetune"
    feature_views: int = 4
    rot_pool: int = 1
    s_x: float = 0.0
    s_q: float = -3.0
    scene_loss_weight: float = 1.0
    precision: Literal["float32", "bfloat16", "auto"] = "float32"

    def __post_init__(self) -> None:
        if self.backbone not in ("finetune", "frozen", "tune_last"):
            raise ValueError(f"backbone must be 'finetune', 'frozen' or 'tune_last', got {self.backbone!r}")
        if self.precision not in ("float32", "bfloat16", "auto"):
            raise ValueError(f"precision must be 'float32', 'bfloat16' or 'auto', got {self.precision!r}")
        if self.feature_views < 1 or self.rot_pool < 1:
            raise ValueError("feature_views and rot_pool must be at least 1")

    def model_config(self, num_scenes: int) -> MSTransformerConfig:
        n = self.layers
        return MSTransformerConfig.paper(
            num_scenes, enc_layers_t=n, dec_layers_t=n, enc_layers_rot=n, dec_layers_rot=n,
            dropout=self.dropout, pretrained_backbone=self.pretrained_backbone, rot_pool=self.rot_pool,
        )


@dataclass(frozen=True)
class PAEStage:
    """PAE distillation from the frozen APR (on cached APR latents of the training images).

    pae_input: "apr_estimate" = the APR's estimated pose and argmax scene go in, the latents of that
    scene are the target (reference code); "ground_truth" = the ground-truth pose and scene go in, the
    latents of the ground-truth scene are the target (the paper's Eq. 1).
    pae_pose_loss_weight: weight of CameraPoseLoss(APR heads(PAE latents), GT pose); the frozen heads
    pass gradients to the PAE (the reference computed this term under no_grad, so it was inert).
    """

    optim: OptimConfig = OptimConfig()
    pae_input: Literal["apr_estimate", "ground_truth"] = "ground_truth"
    pae_pose_loss_weight: float = 1.0
    num_freqs: int = 6
    s_x: float = 0.0
    s_q: float = -3.0

    def __post_init__(self) -> None:
        if self.pae_input not in ("apr_estimate", "ground_truth"):
            raise ValueError(f"pae_input must be 'apr_estimate' or 'ground_truth', got {self.pae_input!r}")

    def model_config(self, num_scenes: int, d_model: int) -> PAEConfig:
        return PAEConfig(num_scenes=num_scenes, d_model=d_model, num_freqs=self.num_freqs)


@dataclass(frozen=True)
class PerturbationConfig:
    """Reference poses of perturbed pairs: "fit" = noise fitted to the APR's errors on the training
    images (times fit_scale: training-set errors understate test errors), "fit_val" = fitted to its
    errors on the validation split (times fit_scale; the starts it will meet), "fixed" = `fixed`."""

    source: Literal["fit", "fit_val", "fixed"] = "fit"
    fit_scale: float = 1.5
    fixed: Perturbation = Perturbation()

    def __post_init__(self) -> None:
        if self.source not in ("fit", "fit_val", "fixed"):
            raise ValueError(f"perturbation source must be 'fit', 'fit_val' or 'fixed', got {self.source!r}")


@dataclass(frozen=True)
class RPRStage:
    """PAE-based RPR (models.pae_rpr.PAERPR): query a, encoded pose b, target relative_pose(a -> b).

    pairs: "camnet" (overlap pairs, reference pose = GT of b), "perturbed" (b = perturbed GT of a,
    drawn afresh every epoch: `perturbed_per_image` per training image) or "both" (every CamNet pair
    plus as many perturbed pairs, on uniformly drawn training images, as make `perturbed_share` of
    the epoch's pairs; with no CamNet pair, as "perturbed").
    finetune_pae: train the PAE inside the RPR too (else frozen). flip_probability: swap a and b of a
    CamNet pair (the reference's augmentation). model.visual_encoder "shared": the frozen APR's cached
    latents are the image latents; "paper": a copy of the APR is fine-tuned on images.
    unrolled_steps: refinement steps trained per pair in sequence; step k starts from step k-1's output
    (detached, as RAFT's iterations) and its target is the relative pose from the query to that start, so
    the RPR also learns the corrections it meets from its own estimates; the loss is the steps' mean.
    1 (the reference): one regression per pair.
    """

    optim: OptimConfig = OptimConfig()
    model: PAERPRConfig = PAERPRConfig()
    pairs: Literal["camnet", "perturbed", "both"] = "camnet"
    camnet: CamNetPairsConfig = CamNetPairsConfig()
    perturbation: PerturbationConfig = PerturbationConfig()
    perturbed_per_image: int = 1
    perturbed_share: float = 0.5
    flip_probability: float = 0.5
    finetune_pae: bool = True
    s_x: float = 0.0
    s_q: float = -3.0
    eval_iterations: int = 3
    unrolled_steps: int = 1

    def __post_init__(self) -> None:
        if self.unrolled_steps < 1:
            raise ValueError(f"unrolled_steps must be at least 1, got {self.unrolled_steps}")
        if self.pairs not in ("camnet", "perturbed", "both"):
            raise ValueError(f"pairs must be 'camnet', 'perturbed' or 'both', got {self.pairs!r}")
        if not 0 <= self.perturbed_share < 1:
            raise ValueError(f"perturbed_share must be in [0, 1), got {self.perturbed_share}")


@dataclass(frozen=True)
class BaselineStage:
    """Image-based RPR and concat PAE-RPR on CamNet pairs (reference: batch 32, lr 1e-3, StepLR 10,
    30 epochs; the paper trains 20 epochs with the PAE frozen). At test time the reference frame
    is the training frame whose pose is nearest the APR estimate; one regression, applied once."""

    optim: OptimConfig = OptimConfig(batch_size=32, lr=1e-3, epochs=20)
    image_rpr: ImageRPRConfig = ImageRPRConfig()
    concat_pae_rpr: ConcatPAERPRConfig = ConcatPAERPRConfig()
    camnet: CamNetPairsConfig = CamNetPairsConfig()
    flip_probability: float = 0.5
    s_x: float = 0.0
    s_q: float = -3.0


@dataclass(frozen=True)
class Profile:
    """Every stage's recipe. image: network input of every stage (train and test transforms).
    eval_batch_size: inference batch for caches and evaluation. num_threads: torch CPU threads."""

    name: str
    image: ImageConfig = ImageConfig()
    apr: APRStage = APRStage()
    pae: PAEStage = PAEStage()
    rpr: RPRStage = RPRStage()
    baselines: BaselineStage = BaselineStage()
    seed: int = 0
    num_threads: int = 2
    eval_batch_size: int = 32


PAPER = Profile(
    name="paper",
    image=ImageConfig(resize=256, crop=224),
    apr=APRStage(optim=OptimConfig(), layers=6),
    pae=PAEStage(optim=OptimConfig()),
    rpr=RPRStage(optim=OptimConfig(), model=PAERPRConfig(num_layers=2, visual_encoder="paper"), pairs="camnet",
                 finetune_pae=True),
    baselines=BaselineStage(),
)

CPU = Profile(
    name="cpu",
    image=ImageConfig(resize=144, crop=128),
    # One thread: two OpenMP threads spin-wait on these oversubscribed cores (18 s a step against 2.2 s).
    # A fine-tuned backbone cost 1.49 s per step of 16 at 128 px (0.79 s of it the orientation branch over 256
    # tokens), so 4 epochs took an hour. Frozen ImageNet Lite0 maps, cached for 4 augmented views of every
    # frame, and the orientation map pooled to 64 tokens buy about 5x the epochs in the same time. Training the
    # stages past the orientation map (the position map's) on the cached maps costs ~1.5x a frozen step and
    # measured better on the validation split: 0.492 m / 10.60 deg against 0.567 m / 10.98 deg frozen (12 epochs);
    # 24 epochs (x0.1 after 18) reached 0.444 m / 9.49 deg, and 0.417 m / 8.85 deg with the backbone's batch-norm
    # statistics really fixed. The same steps over 48 walks instead of 32 (16 epochs, x0.1 after 12) reached
    # 0.346 m / 8.42 deg (reports/recipe-variants.md): coverage, not steps, is what the APR lacked. Over 96
    # walks (the default bundle's data: 8 epochs, x0.1 after 6, the same 10,752 steps) it reached 0.308 m / 9.75 deg
    # on 8 validation walks a scene against the 48 walks' 0.346 / 9.99. The epochs are set for those 96 walks:
    # on 48, --set apr.optim.epochs=16 --set apr.optim.lr_step_epochs=12 --set pae.optim.epochs=40
    # --set pae.optim.lr_step_epochs=30 see the same samples (the APR's 24 / 18 on the benchmark's 32 alone).
    # Batch 32 at lr 3e-4 (half the steps; each --nproc 2 rank's share 16 instead of 8) trains in 86 min where
    # batch 16 at 2e-4 took 105 (`train all --nproc 2`, one run each) and lands within the two batch-16 seeds'
    # spread: 0.306 m / 10.06 deg against 0.308 / 9.75 and 0.320 / 9.99 (reports/recipe-variants.md, "Batch 32").
    # bfloat16 autocast where the CPU has it: epochs of 382-402 s against float32's 391-496 s (the APR 52.9 against
    # 59.2 min), on the same validation walks 0.311 m / 9.65 deg against 0.306 / 10.06 (reports/recipe-variants.md,
    # "bfloat16"); on an AMD EPYC without AVX512-BF16 a step took 7.7 s against 0.73 in float32 (emulated), so "auto".
    apr=APRStage(optim=OptimConfig(batch_size=32, epochs=8, lr=3e-4, lr_step_epochs=6), layers=2,
                 backbone="tune_last", feature_views=4, rot_pool=2, precision="auto"),
    pae=PAEStage(optim=OptimConfig(batch_size=64, epochs=20, lr=1e-3, lr_step_epochs=15)),
    # RPR on cached latents: 91 ms per step of 64 with one thread, 6 x 400 steps ~ 3.6 min; CamNet pairs of the
    # 7000 frames (198k pairs) ~ 1.6 min; its test pass (APR + refinement) ~ 2-4 min.
    rpr=RPRStage(
        optim=OptimConfig(batch_size=64, epochs=6, lr=1e-4, lr_step_epochs=4, max_steps_per_epoch=400),
        # "tokens" (the RPR also attends to the APR's image tokens) refines better than "shared" on the validation
        # split, two seeds each: after one step 0.540 / 0.539 m, 9.32 / 9.19 deg against 0.550 / 0.549 m,
        # 10.26 / 10.53 deg (APR 0.567 m / 10.98 deg).
        model=PAERPRConfig(num_layers=2, visual_encoder="tokens"),
        # Perturbed pairs alone refine best at this scale (reports/synth48/paper-reproduction.md, "Training
        # pairs"); four per training image make 28k pairs an epoch, so the 400-step cap applies as with CamNet pairs.
        pairs="perturbed",
        perturbed_per_image=4,
        camnet=CamNetPairsConfig(grid_cols=32, grid_rows=24),
        finetune_pae=False,
        # Two steps a pair: on 8 validation walks a scene one refinement step lands at 7.03 / 7.23 deg (two seeds)
        # against one step a pair's 8.02, for 1.7x the stage's time (9.8 against 5.7 min, --nproc 2); 200 steps an
        # epoch instead of 400 (one step a pair's cost) keep none of it, 8.06 / 8.10 deg (reports/recipe-variants.md,
        # "Unrolled training steps").
        unrolled_steps=2,
    ),
    baselines=BaselineStage(
        optim=OptimConfig(batch_size=16, lr=1e-3, epochs=1, max_steps_per_epoch=150),
        camnet=CamNetPairsConfig(grid_cols=32, grid_rows=24),
    ),
    num_threads=1,
)

SMOKE = Profile(
    name="smoke",
    image=ImageConfig(resize=64, crop=56),
    apr=APRStage(optim=OptimConfig(batch_size=4, epochs=3, lr=3e-4, lr_step_epochs=10, max_steps_per_epoch=6),
                 layers=1, dropout=0.0, backbone="frozen", feature_views=2, rot_pool=2),
    pae=PAEStage(optim=OptimConfig(batch_size=16, epochs=30, lr=3e-3, lr_step_epochs=100)),
    rpr=RPRStage(
        optim=OptimConfig(batch_size=16, epochs=3, lr=3e-4, lr_step_epochs=10, max_steps_per_epoch=8),
        model=PAERPRConfig(num_layers=1, dim_feedforward=256, dropout=0.0, visual_encoder="shared"),
        pairs="both",
        camnet=CamNetPairsConfig(grid_cols=16, grid_rows=12),
        finetune_pae=False,
    ),
    baselines=BaselineStage(
        optim=OptimConfig(batch_size=4, lr=1e-3, epochs=2, max_steps_per_epoch=4),
        camnet=CamNetPairsConfig(grid_cols=16, grid_rows=12),
    ),
    eval_batch_size=16,
    # One thread: the tests share a 2-core machine, where two spinning OpenMP threads can stall.
    num_threads=1,
)

PROFILES = {p.name: p for p in (SMOKE, CPU, PAPER)}


def replace_path(obj: Any, path: str, value: Any) -> Any:
    """A copy of the frozen dataclass `obj` with the dotted field `path` (e.g. "rpr.optim.epochs") set to
    `value`; AttributeError for a field it does not have."""
    head, _, rest = path.partition(".")
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in dataclasses.fields(obj)}:
        raise AttributeError(f"{type(obj).__name__} has no field {head!r} (override {path!r})")
    inner = replace_path(getattr(obj, head), rest, value) if rest else value
    return dataclasses.replace(obj, **{head: inner})


def get_profile(name: str, **overrides) -> Profile:
    """A named profile, optionally with top-level fields replaced (e.g. seed)."""
    if name not in PROFILES:
        raise KeyError(f"unknown profile {name!r}; choose one of {sorted(PROFILES)}")
    return dataclasses.replace(PROFILES[name], **overrides)
