"""The networks whose checkpoints pass between scripts (Sect. 3.3, 5.1, 5.3), and the BCQ rule.

The LL Gaussian MLP (also the flat BC policy), the collector's squashed SAC actor, the VRN with its
N/E/S/W readout, BC-VRN, the TD3+BC actor; `build_network` rebuilds any of them from a checkpoint
entry. The batch-constrained action selection of stage 2 and HBCQ (Eq. 10-11, 13-14) and the
Polyak update. Widths and the VRN's form: docs/algorithms.md, Shared implementation details.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from common import CROP, DIRECTIONS, FEATURE_DIMS, GRID, PRIOR_CLIP

HIDDEN = 256  # width of the two hidden layers of every MLP
VRN_CHANNELS = 32  # hidden channels of the VRN's 3x3 convolutions
VRN_LAYERS = 3  # 3x3 convolution layers of the VRN trunk (receptive field = the 7 x 7 crop)
LOG_STD_RANGE = (-5.0, 2.0)
VALUE_SCALE = 10.0  # output scale of the non-residual VRN: discounted HL returns lie in [-100, 0]
WALL_SCORE = -1e4  # a masking VRN's value at wall tiles: below any return, finite for a softmax
CENTRE = CROP // 2
READOUT = [(CENTRE + di, CENTRE + dj) for di, dj in DIRECTIONS]  # N, E, S, W neighbour cells


def mlp(in_dim: int, out_dim: int, hidden: int = HIDDEN) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, out_dim))


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor):
    """log N(a; mean, diag(exp(log_std))^2), summed over the action dimensions."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


class Network(nn.Module):
    """A module that remembers its constructor arguments, so that a checkpoint can rebuild it."""

    def __init__(self, **spec):
        super().__init__()
        self.spec = {"type": type(self).__name__, **spec}

    def entry(self) -> dict:
        """What a checkpoint stores of this network."""
        return {"spec": self.spec, "state_dict": {k: v.cpu() for k, v in self.state_dict().items()}}


def input_statistics(inputs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-column mean and standard deviation + 1e-3 of a dataset's inputs (TD3+BC's rule)."""
    return torch.as_tensor(inputs.mean(axis=0)), torch.as_tensor(inputs.std(axis=0) + 1e-3)


class Standardise(nn.Module):
    """x -> (x - mean) / std with a dataset's statistics (`fit`), kept as buffers so that they
    travel in the checkpoint and a reloaded network acts the same."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, inputs: np.ndarray) -> None:
        mean, std = input_statistics(inputs)
        self.mean.copy_(mean)
        self.std.copy_(std)

    def forward(self, x):
        return (x - self.mean) / self.std


class GaussianMLP(Network):
    """The LL policy pi(a | s, z_sg) and the flat BC policy: a plain Gaussian over the actions.

    Mean and log standard deviation from an MLP over the MLP input of form `mlp_input`
    (common.mlp_input; the paper form standardised, see `fit_input`); the dataset's actions are
    clipped to [-1, 1] and modelled without squashing. `action` acts with the mean, or with a
    sample (the evaluation's "sampled" protocol); the rollout clips either to [-1, 1].
    """

    uses_vrn_input = False

    def __init__(self, in_dim: int | None = None, hidden: int = HIDDEN,
                 mlp_input: str = "relative"):
        in_dim = in_dim or FEATURE_DIMS[mlp_input]
        super().__init__(in_dim=in_dim, hidden=hidden, mlp_input=mlp_input)
        self.mlp_input = mlp_input
        self.normalise = Standardise(in_dim) if mlp_input == "paper" else nn.Identity()
        self.body = mlp(in_dim, 4, hidden)

    def fit_input(self, inputs: np.ndarray) -> None:
        """Standardise the paper form by the statistics of `inputs`, the dataset's MLP inputs
        (the relative form is used as it is)."""
        if isinstance(self.normalise, Standardise):
            self.normalise.fit(inputs)

    def forward(self, features, z=None):
        mean, log_std = self.body(self.normalise(features)).chunk(2, dim=-1)
        return mean, log_std.clamp(*LOG_STD_RANGE)

    def log_prob(self, actions, features, z=None):
        return gaussian_log_prob(*self(features, z), actions)

    def action(self, features, z=None, noise=None):
        """The mean action; with `noise` (B, 2) of standard normals, the sample
        mean + std * noise."""
        mean, log_std = self(features, z)
        return mean if noise is None else mean + log_std.exp() * noise


class SquashedGaussianMLP(GaussianMLP):
    """The collector's SAC LL (train_collector.py): a = tanh(u), u ~ N(mean, std) from the same
    MLP as GaussianMLP. Acting takes tanh(mean), so the actions it records lie in (-1, 1), where
    the learners' plain Gaussian models them."""

    def sample(self, features):
        """A reparameterised action and its log density (tanh change of variables)."""
        mean, log_std = self(features)
        u = mean + log_std.exp() * torch.randn_like(mean)
        log_prob = gaussian_log_prob(mean, log_std, u)
        # log |d tanh(u) / du| = 2 (log 2 - u - softplus(-2u)), numerically stable
        log_prob = log_prob - (2 * (np.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def action(self, features, z=None, noise=None):
        mean, log_std = self(features)
        return torch.tanh(mean if noise is None else mean + log_std.exp() * noise)

    def log_prob(self, actions, features, z=None):
        raise NotImplementedError("the learners model recorded actions with GaussianMLP")


class VRN(Network):
    """The Value Refinement Network (Sect. 3.3): z^I (B, 6, 7, 7) -> a refined 7 x 7 value map.

    The values at the centre's N/E/S/W neighbours are the 4 HL action scores: softmax = the
    Soft-VRN policy omega(o | z^I), the scores themselves = Q(z^I, o) (stage 2, HBCQ, the
    collector's DQN). 3x3 convolutions (same padding) see the prior channel relative to the
    agent's tile value v (a plan reads alike wherever the goal is). Two forms:

    - `residual=False`, the default (Sect. 3.3 as printed): the prior crop is an input channel
      (relative, in units of PRIOR_CLIP) beside v / GRID broadcast (how far the goal is), and the
      refined map is the network's output times `value_scale`, on the scale of discounted
      per-step returns. Nothing wires the untrained network's argmax to the prior's.
    - `residual=True` (`--vrn-residual`, an ablation): a learned correction added to the prior
      crop. Its untrained argmax is already the prior's best neighbour, and Q only sees the
      prior's 1-per-tile scale.

    With `mask_walls` (the default), wall tiles (z^I channel 0) get WALL_SCORE, so that no HL
    action points into a wall: the collector's data has no such action, and the residual form
    gets the same from the prior's low wall values.
    """

    def __init__(self, channels: int = VRN_CHANNELS, layers: int = VRN_LAYERS,
                 residual: bool = False, value_scale: float = VALUE_SCALE,
                 mask_walls: bool = True):
        super().__init__(channels=channels, layers=layers, residual=residual,
                         value_scale=value_scale, mask_walls=mask_walls)
        self.residual, self.value_scale, self.mask_walls = residual, value_scale, mask_walls
        convs = [nn.Conv2d(6 if residual else 7, channels, 3, padding=1), nn.ReLU()]
        for _ in range(layers - 1):
            convs += [nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU()]
        self.trunk = nn.Sequential(*convs)
        self.correction = nn.Conv2d(channels, 1, 1)

    def features(self, z):
        """The trunk's (B, channels, 7, 7) features of z^I, its prior relative to the centre."""
        centre = z[:, 1:2, CENTRE:CENTRE + 1, CENTRE:CENTRE + 1]
        relative = z[:, 1:2] - centre
        if self.residual:
            x = torch.cat([z[:, :1], relative, z[:, 2:]], dim=1)
        else:
            distance = (centre / GRID).expand_as(relative)
            x = torch.cat([z[:, :1], relative / PRIOR_CLIP, distance, z[:, 2:]], dim=1)
        # channels-last: the layout in which oneDNN's CPU convolutions are fastest (same values)
        return self.trunk(x.contiguous(memory_format=torch.channels_last))

    def forward(self, z):
        out = self.correction(self.features(z))[:, 0]
        values = z[:, 1] + out if self.residual else self.value_scale * out
        return values.masked_fill(walls_of(z), WALL_SCORE) if self.mask_walls else values

    def scores(self, z):
        return readout(self(z))


def walls_of(z_input):
    """(B, 7, 7) True where z^I (tensor or array) has a wall: the cells a masking VRN gives
    WALL_SCORE."""
    return z_input[:, 0] > 0.5


def readout(value_map):
    """(B, 7, 7) value maps, tensors or arrays -> (B, 4) values of the centre's N, E, S, W
    neighbours."""
    rows, cols = zip(*READOUT)
    return value_map[:, list(rows), list(cols)]


def random_free_options(z_input: np.ndarray, rng: np.random.Generator):
    """For each row of z^I (array), a uniformly random option among those whose neighbour tile is
    free (0 where all four are walls), and whether any is free: (B,) options, (B,) bool."""
    free = ~readout(walls_of(z_input))
    keys = np.where(free, rng.random(free.shape), -1.0)
    return keys.argmax(axis=1), free.any(axis=1)


class BCVRN(Network):
    """BC-VRN (Sect. 5.3): the VRN trunk, its features flattened into a fully-connected head as
    wide as the LL MLP, a linear output of the Gaussian's means and log standard deviations.

    The head also receives the MLP input of form `mlp_input` (towards the goal tile): z^I has no
    position within the tile, which the controller needs near walls (a deviation:
    docs/algorithms.md, Shared implementation details).
    """

    uses_vrn_input = True

    def __init__(self, channels: int = VRN_CHANNELS, layers: int = VRN_LAYERS,
                 hidden: int = HIDDEN, residual: bool = False, mlp_input: str = "relative"):
        super().__init__(channels=channels, layers=layers, hidden=hidden, residual=residual,
                         mlp_input=mlp_input)
        self.mlp_input = mlp_input
        self.vrn = VRN(channels, layers, residual=residual)
        in_dim = FEATURE_DIMS[mlp_input]
        self.normalise = Standardise(in_dim) if mlp_input == "paper" else nn.Identity()
        self.head = mlp(channels * CROP * CROP + in_dim, 4, hidden)

    def forward(self, features, z):
        trunk = self.vrn.features(z).flatten(1)
        x = torch.cat([trunk, self.normalise(features)], dim=1)
        mean, log_std = self.head(x).chunk(2, dim=-1)
        return mean, log_std.clamp(*LOG_STD_RANGE)

    fit_input = GaussianMLP.fit_input
    log_prob = GaussianMLP.log_prob
    action = GaussianMLP.action


class DeterministicMLP(Network):
    """The TD3+BC actor: tanh(MLP(normalised MLP input of form `mlp_input`)), normalised in
    either form (TD3+BC's rule); the statistics are buffers, so they travel in the checkpoint.
    Deterministic: `action` ignores `noise`, so both evaluation protocols act alike."""

    uses_vrn_input = False

    def __init__(self, in_dim: int | None = None, hidden: int = HIDDEN,
                 mlp_input: str = "relative"):
        in_dim = in_dim or FEATURE_DIMS[mlp_input]
        super().__init__(in_dim=in_dim, hidden=hidden, mlp_input=mlp_input)
        self.mlp_input = mlp_input
        self.body = mlp(in_dim, 2, hidden)
        self.register_buffer("feature_mean", torch.zeros(in_dim))
        self.register_buffer("feature_std", torch.ones(in_dim))

    def forward(self, features, z=None):
        return torch.tanh(self.body((features - self.feature_mean) / self.feature_std))

    def action(self, features, z=None, noise=None):
        return self(features)


class TwinQ(nn.Module):
    """The twin critic of TD3+BC and IQL: Q_1, Q_2 over (MLP input normalised by the dataset's
    statistics, action)."""

    def __init__(self, feature_mean: torch.Tensor, feature_std: torch.Tensor):
        super().__init__()
        self.register_buffer("feature_mean", feature_mean)
        self.register_buffer("feature_std", feature_std)
        self.q1, self.q2 = (mlp(len(feature_mean) + 2, 1) for _ in range(2))

    def forward(self, features, actions):
        x = torch.cat([(features - self.feature_mean) / self.feature_std, actions], dim=1)
        return self.q1(x)[:, 0], self.q2(x)[:, 0]


NETWORKS = {cls.__name__: cls for cls in (GaussianMLP, SquashedGaussianMLP, VRN, BCVRN,
                                          DeterministicMLP)}


def build_network(entry: dict) -> Network:
    """Rebuild a network from its checkpoint entry (`Network.entry()`)."""
    spec = dict(entry["spec"])
    net = NETWORKS[spec.pop("type")](**spec)
    net.load_state_dict(entry["state_dict"])
    return net.eval()


# ----------------------------------------------------------------------------------------------
# Batch-constrained action selection (Sect. 4.4, Eq. 10-11, 14)
# ----------------------------------------------------------------------------------------------

BCQ_THRESHOLD = 0.3  # tau_BCQ


def bcq_allowed(imitation_logits: torch.Tensor, threshold: float = BCQ_THRESHOLD) -> torch.Tensor:
    """Eq. (11): o is allowed where omega(o | z) / max_o' omega(o' | z) >= tau_BCQ (every o at
    tau_BCQ = 0: Q's own argmax)."""
    log_probs = torch.log_softmax(imitation_logits, dim=-1)
    return (log_probs - log_probs.max(dim=-1, keepdim=True).values
            >= (np.log(threshold) if threshold > 0 else -np.inf))


def constrained_argmax(q_values: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Eq. (10), (14): the allowed action with the largest Q."""
    return q_values.masked_fill(~allowed, -1e9).argmax(dim=-1)


def bcq_constraint_shares(q_values: torch.Tensor, imitation_logits: torch.Tensor,
                          threshold: float = BCQ_THRESHOLD) -> dict:
    """How far Eq. (11) lets Q overrule the imitation model over states (N, O each): the shares
    of states whose allowed set holds 1, 2, 3 or more options, and the share whose constrained
    argmax of Q (Eq. 10) is not the imitation model's argmax."""
    allowed = bcq_allowed(imitation_logits, threshold)
    counts = allowed.sum(dim=-1)
    overrules = constrained_argmax(q_values, allowed) != imitation_logits.argmax(dim=-1)
    return {"allowed_1": (counts == 1).float().mean().item(),
            "allowed_2": (counts == 2).float().mean().item(),
            "allowed_3_or_more": (counts >= 3).float().mean().item(),
            "overrules_imitation": overrules.float().mean().item()}


def bcq_target(q_next_online: torch.Tensor, q_next_target: torch.Tensor,
               imitation_logits_next: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor,
               dones: torch.Tensor, threshold: float = BCQ_THRESHOLD) -> torch.Tensor:
    """The TD target of Eq. (13): r^Z + (1 - d) gamma^Z Q_target(z', o') (B,), where o' is the
    online Q's argmax at z' among the options the imitation model allows there (Eq. 11, 14).

    q_next_online, q_next_target, imitation_logits_next: (B, O) at z^I_{h_{i+1}}; the rest (B,).
    """
    next_options = constrained_argmax(q_next_online, bcq_allowed(imitation_logits_next, threshold))
    next_values = q_next_target.gather(1, next_options[:, None])[:, 0]
    return rewards + (1.0 - dones) * discounts * next_values


def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Alg. 2, l. 17: phi_target <- tau phi + (1 - tau) phi_target."""
    with torch.no_grad():
        for target_param, param in zip(target.parameters(), online.parameters()):
            target_param.lerp_(param, tau)


def device_of(net: nn.Module) -> torch.device:
    """The device that holds `net`'s parameters."""
    return next(net.parameters()).device
