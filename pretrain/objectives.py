"""Pretraining objectives: MA2CL (masked attentive contrast), MAJOR (joint transition), CURL.

All three take window batches from the dataset sampler::

    batch["obs"]     [B, k+1, N, D] float32  or  [B, k+1, N, H, W, C] uint8   (steps t-k .. t)
    batch["actions"] [B, k+1, N, A] float32  or  [B, k+1, N] int64 (discrete: one-hot inside)

and return ``(loss, metrics)``; metric values are 0-d tensors (no device sync inside the step;
``float()`` them to log). ``window_k`` says how many previous steps an objective needs; the
sampler never builds a window across an episode boundary, so every (t-k, t) pair is one episode.

MA2CL, with each choice a field of :class:`MA2CLOptions` (paper values by default):

1. choose ``masked_agents`` agents per sample (uniformly, vectorised: one ``argsort`` of noise);
2. replace their observation and action at t by ``mask_strategy``: ``previous`` = (o_{t-k}, a_{t-k}),
   ``previous_noise`` = (o_{t-k} + N(0, s^2), a_{t-k}), ``noise`` = (N(0, s^2), N(0, s^2)),
   ``zero`` = (0, 0); s = ``mask_noise_std`` on the encoder's input scale (images: x/255);
3. online encoder + projector (``Linear(E, 512)``, ``GELU``, ``Linear(512, E)``) on the masked team;
   target encoder + target projector (EMA copies, no gradient) on the unmasked team at t;
4. tokens ``[z_hat_i : a_i] + p_i`` (``action_tokens``; ``agent_embedding`` p: sinusoidal, learned,
   none; ``embedding_on="latent"``: ``[z_hat_i + p_i : a_i]``, p of width E, as the authors' code),
   ``recon_blocks`` attention blocks across agents (``recon_block``: pre-LN, or the authors' post-LN
   MAT block with orthogonal gain-0.01 init); the action part is dropped;
5. bilinear logits ``q^T W k`` (W init uniform [0, 1), as CURL and the authors' code), row max
   subtracted, cross-entropy on the masked slots only (averaged over them). Keys (``negatives``):
   ``team`` = the N targets of the same step (the paper's formula), ``batch`` = all B*N targets
   (the authors' code).

EMA (every ``ema_update()``): ``target <- (1 - tau) * target + tau * online`` with tau = 0.01,
i.e. tau is the rate at which the target follows (the paper writes the weights the other way round,
tau * target + (1 - tau) * online, which with tau = 0.01 would make the target a near copy; the
authors' code moves the target by tau, as here). One ``torch._foreach_lerp_`` over all tensors.

MAJOR: latents z_t of all agents and the joint action go through a transformer over interleaved
tokens [z_1, a_1, z_2, a_2, ...]; the obs-token outputs are the predicted latents of t+1 (rolled out
``major_steps`` times); loss = 2 - 2 cos(predictor(projector(z_pred)), target_projector(target_encoder(o))),
BYOL/SPR style, averaged over agents and steps. The predictor is one Linear, or (``major_predictor="mlp"``)
the MA2CL authors' E-512-E MLP.

CURL: per-agent instance contrast: online encoder on one augmentation of o_t, EMA target encoder on
another (random shift by up to ``curl_shift`` pixels for images, Gaussian noise ``curl_noise_std``
for state vectors), bilinear InfoNCE over all B*N agent-steps of the batch.

Every objective reports ``acc``: for MA2CL the masked agent's retrieval accuracy among its keys; for
MAJOR and CURL the same question asked of their predictions (which agent of the step is this),
so chance is 1/N for ``team`` keys. ``online_std`` / ``target_std``: the per-dimension standard
deviation of L2-normalised features (collapse drives it to 0; healthy ~ 1/sqrt(E)).

Registry: each objective is one :class:`Objective` subclass plus its own options dataclass
(subclassing :class:`ObjectiveOptions`), registered with ``@register_objective(name, Options)``.
``ma2cl pretrain --objective``, its ``--loss.*`` flags, the pretraining benchmark and
``ma2cl finetune --aux`` (entries with ``auxiliary=True``) all read :func:`objective_names` /
:func:`get_objective`; :func:`build_objective` builds one.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.pretrain.encoders import Encoder, sinusoidal_embedding
from ma2cl.pretrain.layers import AttentionBlock, mlp

# ----------------------------------------------------------------------------- options


@dataclass
class ObjectiveOptions:
    """Options every objective has; each objective's own options dataclass subclasses this."""

    tau: float = 0.01
    """EMA rate of the target encoder (and target projector): target <- (1 - tau) target + tau online."""


@dataclass
class ProjectedOptions(ObjectiveOptions):
    """Options of the objectives with a projector and an agent embedding (MA2CL, MAJOR)."""

    agent_embedding: Literal["sinusoidal", "learned", "none"] = "sinusoidal"
    """Agent-identity embedding added to the tokens."""
    projector_hidden: int = 512
    """Hidden width of the projector MLP (Linear, GELU, Linear)."""
    target_projector_init: Literal["copy", "independent"] = "copy"
    """Target projector starts as a copy of the online one, or independently initialised (authors' code)."""


@dataclass
class MA2CLOptions(ProjectedOptions):
    """MA2CL: masking, reconstruction and contrast (paper values by default)."""

    masked_agents: int = 1
    """Agents masked per sample, N_m."""
    mask_strategy: Literal["previous", "previous_noise", "noise", "zero"] = "previous"
    """What replaces a masked agent: previous = (o_{t-k}, a_{t-k}); previous_noise = that + noise; noise; zero."""
    k: int = 1
    """How many steps back the 'previous' observation is (o_{t-k})."""
    mask_noise_std: float = 1.0
    """Std of the noise of previous_noise / noise, on the encoder's input scale (images: x/255)."""
    action_tokens: bool = True
    """Append each agent's (masked) action to its token in the reconstruction model."""
    recon_blocks: int = 1
    """Attention blocks of the reconstruction model (pre-LN or post-LN: --loss.recon-block)."""
    recon_heads: int = 1
    """Attention heads of the reconstruction model (must divide E, or E + A with action tokens)."""
    negatives: Literal["team", "batch"] = "team"
    """Keys of the contrast: team = the agents of the same step (paper); batch = all B*N targets (authors' code)."""
    recon_block: Literal["pre-ln", "post-ln"] = "pre-ln"
    """Reconstruction blocks: pre-ln (ours); post-ln = MAT's encoder block, orthogonal gain-0.01 init (authors')."""
    embedding_on: Literal["token", "latent"] = "token"
    """Where the agent embedding is added: token = [z_hat : a] (width E + A, ours); latent = z_hat (width E)
    before the action is appended (authors' code)."""


@dataclass
class MAJOROptions(ProjectedOptions):
    """MAJOR: the joint transition model."""

    major_predictor: Literal["linear", "mlp"] = "linear"
    """Predictor after the projector: linear = Linear(E, E) (ours); mlp = Linear(E, projector-hidden), GELU,
    Linear(., E) (the MA2CL authors' MAJOR: 64-512-64)."""

    major_steps: int = 1
    """Prediction horizon: latents of t+1 .. t+major_steps are predicted."""
    major_blocks: int = 1
    """Attention blocks of the joint transition model."""
    major_heads: int = 1
    """Attention heads of the joint transition model."""


@dataclass
class CURLOptions(ObjectiveOptions):
    """CURL: the augmentations."""

    curl_shift: int = 4
    """Random shift augmentation for images, in pixels (replicate padding)."""
    curl_noise_std: float = 0.1
    """Gaussian noise augmentation for state vectors."""


# ----------------------------------------------------------------------------- shared parts


def projector(e: int, hidden: int) -> nn.Sequential:
    """Projection MLP: [..., E] -> [..., E] (Linear, GELU, Linear)."""
    return mlp([e, hidden, e], nn.GELU)


class Bilinear(nn.Module):
    """Bilinear similarity w(q, k) = q^T W k; W initialised uniform [0, 1)."""

    def __init__(self, e: int):
        super().__init__()
        self.W = nn.Parameter(torch.rand(e, e))

    def forward(self, q: Tensor) -> Tensor:
        """q [..., E] -> q W [..., E] (dot it with keys to get logits)."""
        return q @ self.W


class AgentEmbedding(nn.Module):
    """Agent-identity embedding p [N, width]: sinusoidal (fixed), learned, or none (zeros)."""

    def __init__(self, kind: str, n_agents: int, width: int):
        super().__init__()
        self.kind = kind
        if kind == "learned":
            self.table = nn.Parameter(torch.randn(n_agents, width) * 0.02)
        elif kind == "sinusoidal":
            self.register_buffer("table", sinusoidal_embedding(n_agents, width), persistent=False)
        else:
            self.table = None

    def forward(self, x: Tensor) -> Tensor:
        """x [B, N, width] -> x + p."""
        if self.table is None:
            return x
        return x + self.table[: x.shape[1]].to(x.dtype)


def feature_std(x: Tensor) -> Tensor:
    """Mean over dimensions of the std (over all rows, unbiased) of L2-normalised features x [..., E] (0-d tensor).
    Written as mean, squared deviations, column sums: the same value as ``x.std(dim=0)``, in a third of its time
    on a CPU (whose std kernel reduces across the strided row axis)."""
    x = F.normalize(x.detach().reshape(-1, x.shape[-1]).float(), dim=-1)
    return (x - x.mean(dim=0)).square().sum(dim=0).div(max(x.shape[0] - 1, 1)).sqrt().mean()


def contrast(logits: Tensor, labels: Tensor) -> tuple[Tensor, Tensor]:
    """InfoNCE from bilinear logits [M, K] and the positive's column labels [M]: (mean loss, accuracy)."""
    logits = logits - logits.max(dim=1, keepdim=True).values.detach()
    loss = F.cross_entropy(logits, labels)
    acc = (logits.argmax(dim=1) == labels).float().mean()
    return loss, acc


def _actions_as_float(actions: Tensor, spec: TeamSpec) -> Tensor:
    """actions [..., N, A] float or [..., N] int64 (discrete) -> [..., N, A] float (one-hot for discrete)."""
    if spec.act_kind == "discrete":
        return F.one_hot(actions.long(), spec.act_size).float()
    return actions.float()


class Objective(nn.Module):
    """Base class of a pretraining objective: the online encoder (``.encoder``), its EMA target, the loss.

    A subclass (registered with :func:`register_objective`) implements :meth:`loss`, keeps every
    parameter in child modules (:meth:`state_module` saves all of them but the online encoder, which
    is saved as module ``encoder``), adds each further EMA target with :meth:`add_ema_target`, and
    says what its batches need by setting, in ``__init__``:

    - ``window_k``: window batches hold steps t-k .. t (``batch["obs"]`` [B, k+1, N, ...]);
    - ``masked_agents``: the trainer draws this many distinct agents per sample into
      ``batch["mask_index"]`` [B, masked_agents] int64 from the step's seed (0 = none drawn).
    """

    name: str = ""
    """The registered name (set by :func:`register_objective`)."""
    window_k: int = 1
    masked_agents: int = 0

    def __init__(self, options: ObjectiveOptions, encoder: Encoder, spec: TeamSpec):
        super().__init__()
        if not 0.0 < options.tau <= 1.0:
            raise UserError(f"--loss.tau / --aux-tau {options.tau}: expected 0 < tau <= 1")
        self.options = options
        self.spec = spec
        self.encoder = encoder
        self.target_encoder = copy.deepcopy(encoder).requires_grad_(False)
        self._ema_pairs: list[tuple[nn.Module, nn.Module]] = [(self.target_encoder, self.encoder)]
        self._ema_tensors: tuple[list[Tensor], list[Tensor]] | None = None  # built at the first ema_update

    def add_ema_target(self, target: nn.Module, online: nn.Module) -> None:
        """Make ``target`` follow ``online`` in :meth:`ema_update` (both already child modules)."""
        self._ema_pairs.append((target, online))
        self._ema_tensors = None

    def _apply(self, fn, recurse=True):
        """``.to()``, ``.cuda()``, ... may replace buffers: gather the EMA tensors again after them."""
        self._ema_tensors = None
        return super()._apply(fn, recurse)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        return self.loss(batch)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Window batch -> (loss, metrics); metrics are 0-d tensors and include ``loss`` (and ``acc``
        if the objective has an accuracy: the trainer logs it and validates on it)."""
        raise NotImplementedError

    def check_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The window batch's obs [B, k+1, N, ...] (shape checked against the spec and ``window_k``) and its
        actions as float [B, k+1, N, A] (discrete actions one-hot)."""
        obs, actions = batch["obs"], batch["actions"]
        need = self.window_k + 1
        n, shape = self.spec.n_agents, tuple(self.spec.obs_shape)
        if obs.dim() != 3 + len(shape) or obs.shape[1] < need or obs.shape[2] != n or tuple(obs.shape[3:]) != shape:
            raise ValueError(
                f"{self.name}: batch['obs'] must be [B, >={need}, {n}, {', '.join(map(str, shape))}], "
                f"got {list(obs.shape)}"
            )
        if actions.shape[:3] != obs.shape[:3]:
            raise ValueError(
                f"{self.name}: batch['actions'] {list(actions.shape)} does not match obs "
                f"{list(obs.shape[:3])} in [B, k+1, N]"
            )
        return obs, _actions_as_float(actions, self.spec)

    def ema_tensors(self) -> tuple[list[Tensor], list[Tensor]]:
        """The floating-point (target, online) tensors of every EMA pair, gathered once (walking the modules costs
        more than the update itself)."""
        if self._ema_tensors is None:
            tgt, src = [], []
            for target, online in self._ema_pairs:
                tgt += list(target.parameters()) + list(target.buffers())
                src += list(online.parameters()) + list(online.buffers())
            pairs = [(t, s) for t, s in zip(tgt, src) if t.is_floating_point()]
            self._ema_tensors = ([t for t, _ in pairs], [s for _, s in pairs])
        return self._ema_tensors

    @torch.no_grad()
    def ema_update(self) -> None:
        """target <- (1 - tau) * target + tau * online, for every target/online pair (one foreach op)."""
        torch._foreach_lerp_(*self.ema_tensors(), self.options.tau)

    def state_module(self) -> nn.Module:
        """Every child module except the online encoder (for checkpoints as module ``objective``)."""
        own = list(self.named_parameters(recurse=False)) + list(self.named_buffers(recurse=False))
        if own:
            raise RuntimeError(f"{type(self).__name__} keeps tensors outside child modules")
        return nn.ModuleDict({name: m for name, m in self.named_children() if name != "encoder"})


def _target_projector(online: nn.Module, how: str) -> nn.Module:
    if how == "copy":
        t = copy.deepcopy(online)
    else:
        t = copy.deepcopy(online)
        for m in t.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()
    return t.requires_grad_(False)


# ----------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class ObjectiveEntry:
    """One registered objective: its class, its options dataclass and what it can be used for."""

    name: str
    objective: type[Objective]
    options: type[ObjectiveOptions]
    auxiliary: bool
    """Usable online as an auxiliary loss next to RL (``ma2cl finetune --aux NAME``)."""


_OBJECTIVES: dict[str, ObjectiveEntry] = {}
ObjectiveClass = TypeVar("ObjectiveClass", bound=type[Objective])


def register_objective(
    name: str, options: type[ObjectiveOptions], *, auxiliary: bool = False
) -> Callable[[ObjectiveClass], ObjectiveClass]:
    """Class decorator: make an :class:`Objective` subclass ``--objective NAME`` with its options dataclass.

    ``options`` (a dataclass subclassing :class:`ObjectiveOptions`) becomes the ``--loss.*`` flags of
    ``ma2cl pretrain --objective NAME`` and the ``loss`` field of its saved config;
    ``auxiliary=True`` also offers it as ``ma2cl finetune --aux NAME`` (its loss must then work on
    rollout windows without ``mask_index``). Registering a name again replaces the entry.
    """
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"objective name {name!r}: expected letters, digits, '-' or '_'")
    if not (dataclasses.is_dataclass(options) and isinstance(options, type) and issubclass(options, ObjectiveOptions)):
        raise TypeError(f"objective {name!r}: options must be a dataclass subclassing ObjectiveOptions")

    def register(cls: ObjectiveClass) -> ObjectiveClass:
        if not (isinstance(cls, type) and issubclass(cls, Objective)):
            raise TypeError(f"objective {name!r}: {cls!r} is not an Objective subclass")
        cls.name = name
        _OBJECTIVES[name] = ObjectiveEntry(name, cls, options, auxiliary)
        return cls

    return register


def objective_names(auxiliary: bool = False) -> tuple[str, ...]:
    """Registered objective names in registration order (``auxiliary=True``: only those usable in fine-tuning)."""
    return tuple(n for n, e in _OBJECTIVES.items() if e.auxiliary or not auxiliary)


def get_objective(name: str) -> ObjectiveEntry:
    """The registry entry of objective ``name`` (UserError naming ``--objective`` if there is none)."""
    if name not in _OBJECTIVES:
        raise UserError(f"--objective {name}: expected one of {', '.join(_OBJECTIVES)}")
    return _OBJECTIVES[name]


def build_objective(name: str, options: ObjectiveOptions | None, encoder: Encoder, spec: TeamSpec) -> Objective:
    """The objective ``name`` with ``options`` (None = its defaults) around the online ``encoder`` for ``spec``."""
    entry = get_objective(name)
    if options is None:
        options = entry.options()
    if not isinstance(options, entry.options):
        raise UserError(f"--objective {name}: its options are {entry.options.__name__}, got {type(options).__name__}")
    return entry.objective(options, encoder, spec)


# ----------------------------------------------------------------------------- MA2CL


def _recon_block(width: int, options: MA2CLOptions) -> AttentionBlock:
    """One reconstruction block: pre-LN (ours) or the authors' post-LN MAT block with its gain-0.01 init."""
    if options.recon_block == "post-ln":
        return AttentionBlock(width, options.recon_heads, pre_ln=False).reference_init()
    return AttentionBlock(width, options.recon_heads, pre_ln=True)


@register_objective("ma2cl", MA2CLOptions, auxiliary=True)
class MA2CL(Objective):
    """Masked attentive contrastive learning (Song et al., IJCAI 2023)."""

    options: MA2CLOptions

    def __init__(self, options: MA2CLOptions, encoder: Encoder, spec: TeamSpec):
        super().__init__(options, encoder, spec)
        n, e = spec.n_agents, encoder.embed_dim
        if not 1 <= options.masked_agents <= n:
            raise UserError(f"--loss.masked-agents {options.masked_agents}: expected 1..{n} (the team has {n} agents)")
        if options.k < 1:
            raise UserError(f"--loss.k {options.k}: expected >= 1 (mask with o_(t-k))")
        if options.recon_blocks < 1:
            raise UserError(f"--loss.recon-blocks {options.recon_blocks}: expected >= 1")
        self.window_k = options.k
        self.masked_agents = options.masked_agents  # the trainer draws them with the batch
        self.act_width = spec.act_size if options.action_tokens else 0
        width = e + self.act_width
        if width % options.recon_heads:
            raise UserError(
                f"--loss.recon-heads {options.recon_heads}: must divide the token width {width} "
                f"(embed {e}" + (f" + action {self.act_width})" if self.act_width else ")")
            )
        self.projector = projector(e, options.projector_hidden)
        self.target_projector = _target_projector(self.projector, options.target_projector_init)
        self.agent_embedding = AgentEmbedding(
            options.agent_embedding, n, e if options.embedding_on == "latent" else width
        )
        self.recon = nn.Sequential(*[_recon_block(width, options) for _ in range(options.recon_blocks)])
        self.similarity = Bilinear(e)
        self.add_ema_target(self.target_projector, self.projector)

    def sample_mask(self, batch: int, device: torch.device) -> Tensor:
        """Indices of the masked agents: [B, N_m] int64, distinct within a row, uniform. Drawn from the CPU generator
        (then moved to ``device``), so that a run draws the same masks on either device and a seed-batched
        trainer's per-seed CPU streams cover them."""
        noise = torch.rand(batch, self.spec.n_agents)
        return noise.argsort(dim=1)[:, : self.options.masked_agents].to(device)

    def masked_inputs(
        self, obs_t: Tensor, obs_prev: Tensor, act_t: Tensor, act_prev: Tensor, idx: Tensor
    ) -> tuple[Tensor, Tensor]:
        """obs_t/obs_prev [B, N, ...], act_t/act_prev [B, N, A], idx [B, N_m] masked agents -> masked (obs, act).

        Only the masked rows are built (replacement [B, N_m, ...]) and written into a copy of the
        step: one vectorised index_put, no per-row loop; images stay uint8 unless noise is added.
        """
        strategy, std = self.options.mask_strategy, self.options.mask_noise_std
        scale = 255.0 * std if self.spec.obs_kind == "image" else std
        rows = torch.arange(obs_t.shape[0], device=obs_t.device)[:, None]
        if strategy == "previous":
            o_rep, a_rep = obs_prev[rows, idx], act_prev[rows, idx]
        elif strategy == "previous_noise":
            o_rep = obs_prev[rows, idx].float()
            o_rep = o_rep + scale * torch.randn(o_rep.shape).to(o_rep.device)
            a_rep = act_prev[rows, idx]
        elif strategy == "noise":
            shape = (*idx.shape, *obs_t.shape[2:])
            o_rep = scale * torch.randn(shape).to(obs_t.device)  # the CPU generator, as the masks
            a_rep = std * torch.randn((*idx.shape, act_t.shape[-1])).to(act_t.device)
        else:  # zero
            o_rep = torch.zeros((*idx.shape, *obs_t.shape[2:]), dtype=obs_t.dtype, device=obs_t.device)
            a_rep = torch.zeros((*idx.shape, act_t.shape[-1]), dtype=act_t.dtype, device=act_t.device)
        o_in = obs_t.float() if o_rep.dtype != obs_t.dtype else obs_t.clone()
        a_in = act_t.clone()
        o_in[rows, idx] = o_rep.to(o_in.dtype)
        a_in[rows, idx] = a_rep.to(a_in.dtype)
        return o_in, a_in

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """batch["obs"] [B, k+1, N, ...], batch["actions"] [B, k+1, N, A]; optional batch["mask_index"]
        [B, N_m] int64 fixes which agents are masked (otherwise sampled)."""
        obs, actions = self.check_batch(batch)
        b, _, n = obs.shape[:3]
        k = self.options.k
        obs_t, obs_prev = obs[:, -1], obs[:, -1 - k]
        act_t, act_prev = actions[:, -1], actions[:, -1 - k]
        idx = batch.get("mask_index")
        if idx is None:
            idx = self.sample_mask(b, obs.device)
        o_in, a_in = self.masked_inputs(obs_t, obs_prev, act_t, act_prev, idx)

        z_hat = self.projector(self.encoder(o_in))  # [B, N, E]
        q = self.reconstruct(z_hat, a_in, idx)  # [B, N_m, E]
        with torch.no_grad():
            y = self.target_projector(self.target_encoder(obs_t))  # [B, N, E]

        loss, acc = self.contrast_masked(q, y, idx)
        return loss, {"loss": loss.detach(), "acc": acc, "online_std": feature_std(q), "target_std": feature_std(y)}

    def reconstruct(self, z_hat: Tensor, a_in: Tensor, idx: Tensor) -> Tensor:
        """The reconstruction model's predictions at the masked agents: z_hat [B, N, E], a_in [B, N, A], idx [B, N_m]
        -> [B, N_m, E] (the action part dropped). Only the masked rows go through the last block
        (``AttentionBlock.forward_rows``): the loss reads no other row of its output."""
        latent = self.options.embedding_on == "latent"
        z_in = self.agent_embedding(z_hat) if latent else z_hat
        tokens = torch.cat([z_in, a_in.to(z_hat.dtype)], dim=-1) if self.act_width else z_in
        x = tokens if latent else self.agent_embedding(tokens)
        *blocks, last = self.recon
        for block in blocks:
            x = block(x)
        return last.forward_rows(x, idx)[..., : z_hat.shape[-1]]

    def contrastive_loss(self, y_hat: Tensor, y: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """Bilinear InfoNCE of the masked predictions: y_hat, y [B, N, E], idx [B, N_m] -> (loss, accuracy)."""
        q = y_hat.gather(1, idx[..., None].expand(-1, -1, y.shape[-1]))  # [B, N_m, E] masked predictions only
        return self.contrast_masked(q, y, idx)

    def contrast_masked(self, q: Tensor, y: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """Bilinear InfoNCE: predictions q [B, N_m, E] of the masked agents idx [B, N_m], targets y [B, N, E]
        -> (loss, accuracy)."""
        b, n, e = y.shape
        qw = self.similarity(q)
        if self.options.negatives == "team":
            logits = torch.einsum("bme,bne->bmn", qw, y.to(qw.dtype)).reshape(-1, n)  # [B*N_m, N]
            labels = idx.reshape(-1)
        else:
            logits = qw.reshape(-1, e) @ y.reshape(-1, e).to(qw.dtype).T  # [B*N_m, B*N]
            labels = (torch.arange(b, device=y.device)[:, None] * n + idx).reshape(-1)
        loss, acc = contrast(logits.float(), labels)
        return loss, acc.detach()


# ----------------------------------------------------------------------------- MAJOR


@register_objective("major", MAJOROptions, auxiliary=True)
class MAJOR(Objective):
    """Joint transition model over all agents' latents and actions, BYOL-style loss (Feng et al.)."""

    options: MAJOROptions

    def __init__(self, options: MAJOROptions, encoder: Encoder, spec: TeamSpec):
        super().__init__(options, encoder, spec)
        e = encoder.embed_dim
        if options.major_steps < 1:
            raise UserError(f"--loss.major-steps {options.major_steps}: expected >= 1")
        if e % options.major_heads:
            raise UserError(f"--loss.major-heads {options.major_heads}: must divide --embed-dim {e}")
        self.window_k = options.major_steps
        self.action_embed = nn.Linear(spec.act_size, e)
        self.agent_embedding = AgentEmbedding(options.agent_embedding, spec.n_agents, e)
        self.token_type = nn.Embedding(2, e)
        self.transition = nn.Sequential(
            *[AttentionBlock(e, options.major_heads, pre_ln=True) for _ in range(options.major_blocks)]
        )
        self.transition_ln = nn.LayerNorm(e)
        self.projector = projector(e, options.projector_hidden)
        self.predictor = projector(e, options.projector_hidden) if options.major_predictor == "mlp" else nn.Linear(e, e)
        self.target_projector = _target_projector(self.projector, options.target_projector_init)
        self.add_ema_target(self.target_projector, self.projector)

    def step(self, z: Tensor, action: Tensor) -> Tensor:
        """One transition: latents z [B, N, E], joint action [B, N, A] -> predicted next latents [B, N, E]."""
        b, n, e = z.shape
        zo = self.agent_embedding(z) + self.token_type.weight[0]
        za = self.agent_embedding(self.action_embed(action.to(z.dtype))) + self.token_type.weight[1]
        tokens = torch.stack([zo, za], dim=2).reshape(b, 2 * n, e)  # [z_1, a_1, z_2, a_2, ...]
        h = self.transition_ln(self.transition(tokens))
        return h[:, 0::2]

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """batch["obs"] [B, S+1, N, ...] (S = major_steps; steps t .. t+S), batch["actions"] [B, S+1, N, A]."""
        obs, actions = self.check_batch(batch)
        steps = self.options.major_steps
        obs, actions = obs[:, -1 - steps :], actions[:, -1 - steps :]
        z = self.encoder(obs[:, 0])
        total, accs = 0.0, []
        preds, targets = [], []
        for s in range(steps):
            z = self.step(z, actions[:, s])
            p = F.normalize(self.predictor(self.projector(z)), dim=-1)  # [B, N, E]
            with torch.no_grad():
                y = F.normalize(self.target_projector(self.target_encoder(obs[:, s + 1])), dim=-1)
            total = total + (2 - 2 * (p * y.to(p.dtype)).sum(-1)).mean()
            sim = torch.einsum("bme,bne->bmn", p.detach(), y.to(p.dtype))
            accs.append((sim.argmax(-1) == torch.arange(sim.shape[1], device=sim.device)).float().mean())
            preds.append(p)
            targets.append(y)
        loss = cast(Tensor, total) / steps
        return loss, {
            "loss": loss.detach(),
            "acc": torch.stack(accs).mean(),
            "online_std": feature_std(torch.cat(preds)),
            "target_std": feature_std(torch.cat(targets)),
        }


# ----------------------------------------------------------------------------- CURL


def random_shift(images: Tensor, pad: int) -> Tensor:
    """Shift each image by up to ``pad`` pixels (replicate padding): [M, H, W, C] -> [M, H, W, C] same dtype."""
    m, h, w = images.shape[:3]
    dev = images.device
    dy = torch.randint(-pad, pad + 1, (m, 1), device=dev)
    dx = torch.randint(-pad, pad + 1, (m, 1), device=dev)
    rows = (torch.arange(h, device=dev)[None] + dy).clamp_(0, h - 1)  # [M, H]
    cols = (torch.arange(w, device=dev)[None] + dx).clamp_(0, w - 1)  # [M, W]
    return images[torch.arange(m, device=dev)[:, None, None], rows[:, :, None], cols[:, None, :]]


@register_objective("curl", CURLOptions)
class CURL(Objective):
    """Per-agent instance contrast between two augmentations, bilinear InfoNCE (Laskin et al. 2020)."""

    options: CURLOptions
    window_k = 0

    def __init__(self, options: CURLOptions, encoder: Encoder, spec: TeamSpec):
        super().__init__(options, encoder, spec)
        self.window_k = 0
        self.similarity = Bilinear(encoder.embed_dim)

    def augment(self, obs: Tensor) -> Tensor:
        """obs [B, N, ...] -> an augmented copy (images: random shift; states: Gaussian noise)."""
        if self.spec.obs_kind == "image":
            b, n = obs.shape[:2]
            return random_shift(obs.reshape(b * n, *obs.shape[2:]), self.options.curl_shift).view(obs.shape)
        return obs + self.options.curl_noise_std * torch.randn_like(obs)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """batch["obs"] [B, >=1, N, ...]: the last step is used."""
        obs, _ = self.check_batch(batch)
        o = obs[:, -1]
        b, n = o.shape[:2]
        q = self.encoder(self.augment(o))  # [B, N, E]
        with torch.no_grad():
            k = self.target_encoder(self.augment(o))
        e = q.shape[-1]
        logits = self.similarity(q).reshape(-1, e) @ k.reshape(-1, e).to(q.dtype).T  # [B*N, B*N]
        loss, _ = contrast(logits.float(), torch.arange(b * n, device=o.device))
        team = torch.einsum("bme,bne->bmn", self.similarity(q.detach()), k.to(q.dtype))
        acc = (team.argmax(-1) == torch.arange(n, device=o.device)).float().mean()
        return loss, {"loss": loss.detach(), "acc": acc, "online_std": feature_std(q), "target_std": feature_std(k)}
