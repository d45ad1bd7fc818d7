"""TWISTER's world model (Burchi & Timofte, ICLR 2025): a CNN encoder to 32 categoricals, a
Transformer state-space model (TSSM), a decoder from the stochastic state, reward and continue
heads on the model state ``s = [z, h]``, and action-conditioned contrastive predictive coding.

Names follow TD-MPC2's verbs where they fit: ``encode`` (image -> posterior), ``observe`` (the
TSSM over a replayed sequence), ``next`` (one imagined step with a KV cache), ``feat``.
The posterior depends on the image alone; the prior (and ``h``) come from the Transformer over
past ``[z, a]`` tokens. ``losses`` returns every world-model loss term as a dict (unweighted);
``SCALES`` gives the published weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flatwm.nn.transformer import CausalTransformer, KVCache
from flatwm.nn.twohot import TwoHot
from flatwm.rng import rng_snapshot

COMPONENTS = ("encoder", "decoder", "dynamics", "reward", "cont", "cpc")
SCALES = {"image": 1.0, "kl_dynamics": 0.5, "kl_representation": 0.1, "reward": 1.0, "cont": 1.0, "cpc": 1.0}


@dataclass(frozen=True)
class TwisterDims:
    num_actions: int
    channels: int = 3
    image_size: int = 64
    cnn: int = 32  # encoder widths cnn x (1, 2, 4, 8)
    stoch: int = 32  # categorical variables
    classes: int = 32  # classes per variable
    hidden: int = 512  # TSSM width, MLP widths
    mlp_layers: int = 2
    blocks: int = 4
    heads: int = 8
    ffn_ratio: int = 2
    dropout: float = 0.1
    context: int = 8  # past steps each step attends to
    cpc_steps: int = 10
    bins: int = 255
    unimix: float = 0.01

    @property
    def z_dim(self) -> int:
        return self.stoch * self.classes

    @property
    def feat_dim(self) -> int:
        return self.z_dim + self.hidden


# ---- initialisation and distributions ------------------------------------------------------


@torch.no_grad()
def dreamer_normal_(w: Tensor) -> Tensor:
    """DreamerV3's truncated normal: std sqrt(2 / (fan_in + fan_out)) / 0.8796, cut at 2 std."""
    fan_in, fan_out = nn.init._calculate_fan_in_and_fan_out(w)
    std = math.sqrt(2.0 / (fan_in + fan_out)) / 0.87962566103423978
    return nn.init.trunc_normal_(w, 0.0, std, -2 * std, 2 * std)


def mixed_logits(logits: Tensor, unimix: float) -> Tensor:
    """Log-probabilities of ``(1 - unimix) softmax(logits) + unimix / K``."""
    probs = F.softmax(logits, -1)
    return torch.log((1 - unimix) * probs + unimix / logits.shape[-1])


def straight_through_sample(logp: Tensor) -> Tensor:
    """A one-hot sample whose gradient is that of its probabilities."""
    probs = logp.exp()
    index = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(probs.shape[:-1])
    return F.one_hot(index, probs.shape[-1]).to(probs) + probs - probs.detach()


def straight_through_mode(logp: Tensor) -> Tensor:
    one_hot = F.one_hot(logp.argmax(-1), logp.shape[-1]).to(logp)
    return one_hot + logp - logp.detach()


def categorical_kl(logp: Tensor, logq: Tensor) -> Tensor:
    """KL(p || q) of independent categoricals, summed over the variables (dim -2)."""
    return (logp.exp() * (logp - logq)).sum((-1, -2))


# ---- modules ---------------------------------------------------------------------------------


class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of an NCHW map."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def dense(sizes: list[int]) -> nn.Sequential:
    """Bias-free Linear -> LayerNorm(eps 1e-3) -> SiLU blocks, DreamerV3-initialised."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        linear = nn.Linear(a, b, bias=False)
        dreamer_normal_(linear.weight)
        layers += [linear, nn.LayerNorm(b, eps=1e-3), nn.SiLU()]
    return nn.Sequential(*layers)


class Head(nn.Module):
    """An MLP on the model state and a linear output (zero-initialised for two-hot heads)."""

    def __init__(self, in_dim: int, hidden: int, layers: int, out: int, zero: bool) -> None:
        super().__init__()
        self.mlp = dense([in_dim] + [hidden] * layers)
        self.out = nn.Linear(hidden, out)
        if zero:
            nn.init.zeros_(self.out.weight)
        else:
            nn.init.xavier_uniform_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.mlp(x))


class Encoder(nn.Module):
    def __init__(self, d: TwisterDims) -> None:
        super().__init__()
        self.d = d
        widths = [d.channels, d.cnn, 2 * d.cnn, 4 * d.cnn, 8 * d.cnn]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            conv = nn.Conv2d(a, b, 4, 2, bias=False)
            dreamer_normal_(conv.weight)
            # TF-style "same" padding for an even kernel: one before, two after
            layers += [nn.ZeroPad2d((1, 2, 1, 2)), conv, ChannelNorm(b, eps=1e-3), nn.SiLU()]
        self.cnn = nn.Sequential(*layers)
        side = d.image_size // 16
        self.proj = nn.Linear(8 * d.cnn * side * side, d.z_dim)
        nn.init.xavier_uniform_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, image: Tensor) -> Tensor:
        """Images in [-0.5, 0.5], shape (..., C, H, W) -> posterior log-probabilities (..., S, K)."""
        lead = image.shape[:-3]
        # channels-last memory makes the per-pixel LayerNorms contiguous (~15% faster on CPU)
        x = image.reshape(-1, *image.shape[-3:]).contiguous(memory_format=torch.channels_last)
        x = self.cnn(x).flatten(1)
        logits = self.proj(x).view(*lead, self.d.stoch, self.d.classes)
        return mixed_logits(logits, self.d.unimix)


class Decoder(nn.Module):
    def __init__(self, d: TwisterDims) -> None:
        super().__init__()
        self.d = d
        self.side = d.image_size // 16
        self.proj = nn.Linear(d.z_dim, 8 * d.cnn * self.side * self.side)
        nn.init.xavier_uniform_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        widths = [8 * d.cnn, 4 * d.cnn, 2 * d.cnn, d.cnn, d.channels]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            last = i == len(widths) - 2
            conv = nn.ConvTranspose2d(a, b, 4, 2, padding=1, bias=last)
            if last:
                nn.init.xavier_uniform_(conv.weight)
                nn.init.zeros_(conv.bias)
            else:
                dreamer_normal_(conv.weight)
            layers += [conv] if last else [conv, ChannelNorm(b, eps=1e-3), nn.SiLU()]
        self.cnn = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        """Flat stochastic states (..., S*K) -> images (..., C, H, W) (the MSE mean)."""
        lead = z.shape[:-1]
        x = self.proj(z).view(-1, 8 * self.d.cnn, self.side, self.side).contiguous(memory_format=torch.channels_last)
        return self.cnn(x).view(*lead, self.d.channels, self.d.image_size, self.d.image_size)


class TSSM(nn.Module):
    """The Transformer state-space model: ``h_t = Transformer([z_{t-1}, a_{t-1}], past)``,
    prior ``p(z_t | h_t)``. A learned initial ``h`` gives the ``z`` before an episode's first step."""

    def __init__(self, d: TwisterDims) -> None:
        super().__init__()
        self.d = d
        self.mixer = nn.Sequential(
            nn.Linear(d.z_dim + d.num_actions, d.hidden, bias=False),
            nn.LayerNorm(d.hidden, eps=1e-3),
            nn.SiLU(),
            nn.Linear(d.hidden, d.hidden, bias=False),
            nn.LayerNorm(d.hidden, eps=1e-3),
        )
        for m in self.mixer:
            if isinstance(m, nn.Linear):
                dreamer_normal_(m.weight)
        self.transformer = CausalTransformer(d.hidden, d.blocks, d.heads, d.ffn_ratio * d.hidden, d.dropout, d.context)
        self.prior = nn.Linear(d.hidden, d.z_dim)
        nn.init.xavier_uniform_(self.prior.weight)
        nn.init.zeros_(self.prior.bias)
        self.initial_h = nn.Parameter(torch.zeros(d.hidden))

    def prior_logp(self, h: Tensor) -> Tensor:
        return mixed_logits(self.prior(h).view(*h.shape[:-1], self.d.stoch, self.d.classes), self.d.unimix)

    def initial_z(self) -> Tensor:
        """The mode of the prior at the learned initial ``h`` (flat, shape (S*K,))."""
        return straight_through_mode(self.prior_logp(self.initial_h)).flatten(-2)

    def _tokens(self, prev_z: Tensor, prev_a: Tensor, is_first: Tensor) -> Tensor:
        first = is_first[..., None].to(prev_z)
        prev_z = prev_z * (1 - first) + self.initial_z() * first
        prev_a = prev_a * (1 - first)
        return self.mixer(torch.cat([prev_z, prev_a], -1))

    def observe(self, z: Tensor, actions: Tensor, is_first: Tensor) -> tuple[Tensor, Tensor, KVCache]:
        """A replayed window: posteriors ``z`` (B, T, S*K), ``actions[t]`` the one-hot action that
        led to step t (B, T, A), ``is_first`` (B, T). The window's first step starts from the
        initial state, as the official code does. Returns ``h`` (B, T, D), the prior
        log-probabilities (B, T, S, K) and the per-step keys/values."""
        prev_z = torch.cat([self.initial_z().expand_as(z[:, :1]), z[:, :-1]], 1)
        first = is_first.clone()
        first[:, 0] = 1
        x = self._tokens(prev_z, actions, first)
        h, cache = self.transformer(x, first)
        return h, self.prior_logp(h), cache

    def next(
        self, z: Tensor, action: Tensor, cache: KVCache | None, is_first: Tensor
    ) -> tuple[Tensor, Tensor, KVCache]:
        """One step: from the current ``z`` (B, S*K) and action (B, A), ``h`` of the next step,
        its prior log-probabilities, and the cache trimmed to the attention context."""
        x = self._tokens(z[:, None], action[:, None], is_first[:, None])
        h, cache = self.transformer(x, is_first[:, None], cache)
        return h[:, 0], self.prior_logp(h[:, 0]), cache.last(self.d.context)

    forward = observe  # so that functional_call(tssm, params, ...) observes


class ContrastiveHead(nn.Module):
    """Two ELU MLPs: the model state (plus the next ``k`` actions) and a posterior embedding."""

    def __init__(self, feat_dim: int, embed_dim: int, hidden: int) -> None:
        super().__init__()
        self.feats = nn.Sequential(nn.Linear(feat_dim, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU())
        self.embed = nn.Sequential(nn.Linear(embed_dim, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU())


def info_nce(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """InfoNCE of row i of ``x`` against row i of ``y``, every other row a negative; and accuracy."""
    logits = x.float() @ y.float().T
    loss = torch.logsumexp(logits, -1) - logits.diagonal()
    accuracy = (logits.argmax(-1) == torch.arange(len(x), device=x.device)).float().mean()
    return loss.mean(), accuracy


def _bilinear_index(size_out: int, box: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Source indices and weights of ``F.interpolate(mode='bilinear', align_corners=False)`` from
    boxes of ``box`` (N,) pixels to ``size_out``: the lower index, the upper one, the upper weight."""
    scale = box.float()[:, None] / size_out
    src = ((torch.arange(size_out, dtype=torch.float32)[None] + 0.5) * scale - 0.5).clamp(min=0)
    low = src.floor().long()
    high = torch.minimum(low + 1, box[:, None] - 1)
    return low, high, src - low


def random_resized_crop(
    images: Tensor, scale: tuple[float, float] = (0.25, 1.0), ratio: tuple[float, float] = (0.75, 4 / 3)
) -> Tensor:
    """An independent RandomResizedCrop of every image (N, C, H, W), resized back to (H, W).

    The box is drawn as torchvision draws it (area fraction uniform in ``scale``, aspect ratio
    log-uniform in ``ratio``, the first of 10 tries that fits, else the whole image clipped to
    ``ratio``), from torch's generator so that a SAM pass can replay it. A box is never larger
    than the image, so the resize only enlarges, where bilinear with and without antialiasing
    agree; it is written as gathers to treat all N images at once.
    """
    n, c, h, w = images.shape
    tries = 10
    target = h * w * torch.empty(n, tries).uniform_(*scale)
    aspect = torch.exp(torch.empty(n, tries).uniform_(math.log(ratio[0]), math.log(ratio[1])))
    cw = torch.round(torch.sqrt(target * aspect)).long()
    ch = torch.round(torch.sqrt(target / aspect)).long()
    ok = (cw > 0) & (ch > 0) & (cw <= w) & (ch <= h)
    u = torch.rand(n, tries, 2)
    first = ok.long().argmax(1)
    pick = torch.arange(n)
    bw, bh = cw[pick, first], ch[pick, first]
    top = (u[pick, first, 0] * (h - bh + 1)).long()
    left = (u[pick, first, 1] * (w - bw + 1)).long()
    # no try fitted: the whole image, clipped to the ratio range, centred
    none = ~ok.any(1)
    if none.any():
        fw = min(w, round(h * ratio[1])) if w / h > ratio[1] else w
        fh = min(h, round(w / ratio[0])) if w / h < ratio[0] else h
        bw, bh = torch.where(none, fw, bw), torch.where(none, fh, bh)
        top, left = torch.where(none, (h - bh) // 2, top), torch.where(none, (w - bw) // 2, left)
    y0, y1, wy = _bilinear_index(h, bh)
    x0, x1, wx = _bilinear_index(w, bw)
    y0, y1, x0, x1 = y0 + top[:, None], y1 + top[:, None], x0 + left[:, None], x1 + left[:, None]
    dev = images.device
    wy, wx = wy.to(dev, images.dtype), wx.to(dev, images.dtype)

    def rows(index: Tensor) -> Tensor:
        return images.gather(2, index.to(dev)[:, None, :, None].expand(n, c, h, w))

    def cols(x: Tensor, index: Tensor) -> Tensor:
        return x.gather(3, index.to(dev)[:, None, None, :].expand(n, c, h, w))

    top_rows, bottom_rows = rows(y0), rows(y1)
    vertical = top_rows + (bottom_rows - top_rows) * wy[:, None, :, None]
    left_px, right_px = cols(vertical, x0), cols(vertical, x1)
    return left_px + (right_px - left_px) * wx[:, None, None, :]


class TwisterWorldModel(nn.Module):
    def __init__(self, d: TwisterDims) -> None:
        super().__init__()
        self.d = d
        self.encoder = Encoder(d)
        self.decoder = Decoder(d)
        self.dynamics = TSSM(d)
        self.reward = Head(d.feat_dim, d.hidden, d.mlp_layers, d.bins, zero=True)
        self.cont = Head(d.feat_dim, d.hidden, d.mlp_layers, 1, zero=False)
        self.cpc = nn.ModuleList(
            ContrastiveHead(d.feat_dim + k * d.num_actions, d.z_dim, d.hidden) for k in range(d.cpc_steps)
        )
        self.twohot = TwoHot(d.bins, -20.0, 20.0)

    def component(self, name: str) -> nn.Module:
        if name not in COMPONENTS:
            raise KeyError(f"unknown world-model component {name!r}; components: {', '.join(COMPONENTS)}")
        return getattr(self, name)

    def parameter_counts(self) -> dict[str, int]:
        counts = {name: sum(p.numel() for p in self.component(name).parameters()) for name in COMPONENTS}
        counts["world_model"] = sum(counts.values())
        return counts

    @staticmethod
    def feat(z: Tensor, h: Tensor) -> Tensor:
        return torch.cat([z, h], -1)

    def encode(self, obs: Tensor) -> Tensor:
        """uint8 images -> posterior log-probabilities."""
        return self.encoder(obs.float() / 255.0 - 0.5)

    def losses(
        self, obs: Tensor, actions: Tensor, rewards: Tensor, conts: Tensor, is_first: Tensor
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Every loss term on a replayed window (batch-major: obs (B, T, C, H, W) uint8, actions
        (B, T, A), rewards and conts (B, T), is_first (B, T)), unweighted, and what the actor and
        critic need (detached): the posteriors' ``z``, ``h`` and the per-step keys/values."""
        d = self.d
        b, t = actions.shape[:2]
        images = obs.float() / 255.0 - 0.5
        post_logp = self.encoder(images)
        z = straight_through_sample(post_logp).flatten(-2)
        observe_rng = rng_snapshot(obs.device)  # a SAM pass on the TSSM alone replays its dropout
        h, prior_logp, cache = self.dynamics.observe(z, actions, is_first)
        feat = self.feat(z, h)
        terms: dict[str, Tensor] = {}
        terms["image"] = ((self.decoder(z) - images) ** 2).sum((-3, -2, -1)).mean()
        kl_dyn = categorical_kl(post_logp.detach(), prior_logp)
        kl_rep = categorical_kl(post_logp, prior_logp.detach())
        terms["kl_dynamics"] = kl_dyn.clamp(min=1.0).mean()  # free nats: 1
        terms["kl_representation"] = kl_rep.clamp(min=1.0).mean()
        terms["reward"] = self.twohot.cross_entropy(self.reward(feat), rewards[..., None]).mean()
        cont_logit = self.cont(feat)[..., 0]
        terms["cont"] = F.binary_cross_entropy_with_logits(cont_logit, conts, reduction="mean")
        # contrastive predictive coding: the prior state (plus the next k actions) against the
        # posterior of an independently cropped view k steps later; weights 0.75^k, normalised
        crops = random_resized_crop(images.flatten(0, 1)).view_as(images)
        z_aug = straight_through_sample(self.encoder(crops)).flatten(-2)
        prior_feat = self.feat(straight_through_sample(prior_logp).flatten(-2), h)
        weights = [0.75**k for k in range(d.cpc_steps)]
        cpc, metrics = 0.0, {}
        for k, head in enumerate(self.cpc):
            x = prior_feat[:, : t - k]
            if k:
                x = torch.cat([x, *(actions[:, 1 + j : t - k + 1 + j] for j in range(k))], -1)
            loss, acc = info_nce(head.feats(x).flatten(0, 1), head.embed(z_aug[:, k:]).flatten(0, 1))
            cpc = cpc + weights[k] / sum(weights) * loss
            metrics[f"cpc_acc_{k}"] = acc
        terms["cpc"] = cpc
        aux = {
            "z": z.detach(),
            "z_live": z,  # with its graph: a SAM pass on the TSSM still trains the encoder through it
            "h": h.detach(),
            "keys": cache,
            "post_logp": post_logp.detach(),
            "observe_rng": observe_rng,
            **metrics,
        }
        return terms, aux

    forward = losses  # so that functional_call(model, params, ...) computes the losses
