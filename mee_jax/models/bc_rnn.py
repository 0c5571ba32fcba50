"""BC-RNN: the observation encoder, a 2-layer LSTM over the history steps, and an MLP head that regresses the
action chunk at every step (paper appendix: 2-layer RNN, hidden 1024, 2-layer MLP head, hidden 1024; ~20M)."""

from __future__ import annotations

import dataclasses

import jax
from flax import linen as nn

from mee_jax.models.encoders import ObservationEncoder
from mee_jax.models.layers import MLP
from mee_jax.models.policy import SHARED_PRESETS, Batch, PolicyConfig, RegressionPolicy


@dataclasses.dataclass(frozen=True)
class BCRNNConfig(PolicyConfig):
    """Attributes (beyond ``PolicyConfig``):
    rnn_hidden: LSTM hidden size. rnn_layers: stacked LSTM layers.
    head_hidden: MLP head width. head_layers: hidden layers of the head (before the output layer).
    """

    rnn_hidden: int
    rnn_layers: int
    head_hidden: int
    head_layers: int


PRESETS = {
    "paper": BCRNNConfig(
        **SHARED_PRESETS["paper"], rnn_hidden=1024, rnn_layers=2, head_hidden=1024, head_layers=2
    ),
    "small": BCRNNConfig(**SHARED_PRESETS["small"], rnn_hidden=256, rnn_layers=2, head_hidden=256, head_layers=2),
    "tiny": BCRNNConfig(**SHARED_PRESETS["tiny"], rnn_hidden=64, rnn_layers=2, head_hidden=64, head_layers=2),
}


class BCRNN(nn.Module):
    """Observation (B, T, ...) -> predicted chunks (B, T, K, D); the prediction at t reads steps <= t.

    Padded leading steps enter the LSTM as zero features, so they do not carry their content forward.
    """

    config: BCRNNConfig

    @nn.compact
    def __call__(self, observation: Batch) -> jax.Array:
        c = self.config
        x = ObservationEncoder(c, name="observation")(observation)
        for _ in range(c.rnn_layers):
            x = nn.RNN(nn.OptimizedLSTMCell(c.rnn_hidden))(x)
        chunk = MLP((*[c.head_hidden] * c.head_layers, c.chunk * c.action_dim), name="head")(x)
        return chunk.reshape(*x.shape[:2], c.chunk, c.action_dim)


def build(config: BCRNNConfig) -> RegressionPolicy:
    """The policy of a config."""
    return RegressionPolicy("bc_rnn", config, BCRNN(config))
