"""Sensor models: what the controller gets from the plant, as pure functions.

The plant reports the truth each control period as `Signals` (pose q, rate qd and the
interaction wrench, each (18,)); `sense` turns it into the `Signals` the controller
measures. Each channel (pose, velocity, wrench) runs the same chain, per component:

    raw     = quantise(saturate(truth + bias + noise))      the transducer and its ADC
    late    = raw of `latency` periods ago                  transport delay (n periods)
    sample  = last delivered value if the sample is lost    dropout, hold last value
    out     = out + alpha (sample - out)                    first-order low-pass (alpha = 1: off)

noise ~ N(0, noise_std^2) per component; a lost sample (probability `dropout` per channel
and period) keeps the previous value. The random draws of period k come from
`fold_in(PRNGKey(seed), k)` and depend on nothing else, so they are drawn apart from the
chain (`sensor_noise`): a rollout draws them for a block of periods in one vectorised call
(the same numbers, bit for bit, as one call per period) instead of a few small PRNG
operations inside every step. Every
setting except the latency is an array leaf (differentiable: the quantiser passes the
gradient straight through; vmappable). The latency is a buffer length and so static
(`SensorLayout`), as is `exact_state`: the pose and velocity are then passed through
untouched (today's ideal encoders; their parameters are unused) — the default.

With the defaults (exact state, noise-free unfiltered wrench) the measured wrench is
the plant's and `jb.simulate` gives the numbers it gave before sensors existed.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

CHANNELS = ("pose", "velocity", "wrench")


class Signals(NamedTuple):
    """One sample of the brace's signals, truth (from a plant) or measurement (to a controller)."""

    q: jnp.ndarray  # (18,) ring poses (m, rad), see _types.py
    qd: jnp.ndarray  # (18,) their rates dq/dt
    wrench: jnp.ndarray  # (18,) generalised wrench the brace exerts on the torso (N, N m)


class ChannelParams(NamedTuple):
    """Sensor model of one channel; per-component arrays are (18,) in the units of the channel."""

    noise_std: jnp.ndarray  # (18,) white noise standard deviation
    bias: jnp.ndarray  # (18,) constant offset
    quantum: jnp.ndarray  # (18,) quantisation step; 0 = off
    saturation: jnp.ndarray  # (18,) |reading| clipped to this; inf = off
    dropout: jnp.ndarray  # () probability that a period's sample is lost (value held)
    filter_alpha: jnp.ndarray  # () first-order low-pass coefficient in (0, 1]; 1 = off


class SensorParams(NamedTuple):
    """Sensor model of each of the three channels (`ChannelParams`): pose, velocity, wrench."""

    pose: ChannelParams
    velocity: ChannelParams
    wrench: ChannelParams


class SensorLayout(NamedTuple):
    """Static structure of the sensors (hashable; part of the Scenario)."""

    latency: tuple = (0, 0, 0)  # periods of delay of pose, velocity, wrench
    exact_state: bool = True  # pose and velocity are the plant's, untouched


class SensorState(NamedTuple):
    """What the sensors remember between periods (`sensor_init` / `sense`)."""

    delay: tuple  # per channel (latency, 18) raw samples, oldest first (latency 0: (0, 18))
    held: Signals  # last delivered sample per channel (dropout)
    filtered: Signals  # low-pass state per channel (the last output)


def ideal_channel(filter_alpha=1.0) -> ChannelParams:
    """A channel that passes its input through (noise, bias, quantum 0; no saturation, dropout)."""
    z = jnp.zeros(18)
    return ChannelParams(noise_std=z, bias=z, quantum=z, saturation=jnp.full(18, jnp.inf),
                         dropout=jnp.asarray(0.0, dtype=jnp.float64),
                         filter_alpha=jnp.asarray(filter_alpha, dtype=jnp.float64))


def ideal_sensors() -> SensorParams:
    """Every channel ideal (`ideal_channel`): the measurement is the truth."""
    return SensorParams(ideal_channel(), ideal_channel(), ideal_channel())


def lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    """First-order low-pass coefficient for a cutoff (Hz) sampled at dt (s); 0 Hz = off (1.0).

    Backward-Euler discretisation of tau y' + y = u with tau = 1 / (2 pi f_c):
    alpha = dt / (dt + tau).
    """
    import math

    if cutoff_hz <= 0:
        return 1.0
    tau = 1.0 / (2 * math.pi * cutoff_hz)
    return dt / (dt + tau)


class SensorNoise(NamedTuple):
    """The random draws of one period (`sensor_noise`), per channel (pose, velocity, wrench)."""

    normal: jnp.ndarray  # (3, 18) standard normal draws, scaled by each channel's noise_std
    uniform: jnp.ndarray  # (3,) uniform [0, 1) draws, compared with each channel's dropout


def sensor_noise(layout: SensorLayout, seed, k) -> SensorNoise:
    """The random draws of period k for the noise seed `seed` (uint32 array or int).

    From `sensor_key(seed, k)`: one key per channel, each split into a noise key (18 normals)
    and a dropout key (one uniform). Channels that `layout.exact_state` passes through draw
    nothing (zeros). Vectorise over k with jax.vmap to draw a block of periods at once.
    """
    keys = jax.random.split(sensor_key(seed, k), 3)
    normals, uniforms = [], []
    for i, name in enumerate(CHANNELS):
        if layout.exact_state and name != "wrench":
            normals.append(jnp.zeros(18, jnp.float64)), uniforms.append(jnp.zeros((), jnp.float64))
            continue
        k_noise, k_drop = jax.random.split(keys[i])
        normals.append(jax.random.normal(k_noise, (18,), dtype=jnp.float64))
        uniforms.append(jax.random.uniform(k_drop, dtype=jnp.float64))
    return SensorNoise(jnp.stack(normals), jnp.stack(uniforms))


def _transduce(p: ChannelParams, truth, normal):
    """Bias, noise (`normal`: (18,) standard normal draws), saturation and quantisation of
    one channel's (18,) sample."""
    x = truth + p.bias + p.noise_std * normal
    x = jnp.clip(x, -p.saturation, p.saturation)
    on = p.quantum > 0
    step = jnp.where(on, p.quantum, 1.0)
    rounded = jnp.round(x / step) * step
    # straight-through: the value is quantised, the gradient is that of x
    return jnp.where(on, x + jax.lax.stop_gradient(rounded - x), x)


def _channel(p: ChannelParams, buf, held, filtered, truth, normal, uniform):
    """One period of one channel: returns (output, buffer, held, filtered)."""
    raw = _transduce(p, truth, normal)
    if buf.shape[0]:  # latency: deliver the oldest, push the newest
        late, buf = buf[0], jnp.concatenate([buf[1:], raw[None]])
    else:
        late = raw
    lost = uniform < p.dropout
    sample = jnp.where(lost, held, late)
    out = filtered + p.filter_alpha * (sample - filtered)
    return out, buf, sample, out


def sensor_init(layout: SensorLayout, truth: Signals) -> SensorState:
    """Sensor state before period 0: the brace has been at rest at `truth` (every buffer,
    hold and filter state holds it)."""
    bufs = tuple(jnp.broadcast_to(x, (n, 18)) for x, n in zip(truth, layout.latency))
    return SensorState(delay=bufs, held=truth, filtered=truth)


def sense(params: SensorParams, layout: SensorLayout, state: SensorState, truth: Signals,
          noise: SensorNoise):
    """One period: the measurement of `truth` (Signals) and the new SensorState.

    noise: this period's random draws, `sensor_noise(layout, seed, k)`.
    """
    outs, bufs, helds, filts = [], [], [], []
    for i, name in enumerate(CHANNELS):
        if layout.exact_state and name != "wrench":
            out, buf, held, filt = truth[i], state.delay[i], truth[i], truth[i]
        else:
            out, buf, held, filt = _channel(getattr(params, name), state.delay[i], state.held[i],
                                            state.filtered[i], truth[i], noise.normal[i], noise.uniform[i])
        outs.append(out), bufs.append(buf), helds.append(held), filts.append(filt)
    return Signals(*outs), SensorState(tuple(bufs), Signals(*helds), Signals(*filts))


def sensor_key(seed, k):
    """The PRNG key of period k (int) for the noise seed `seed` (uint32 array or int)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), k)
