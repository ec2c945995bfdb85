"""Counter-based random numbers of the scenes: every draw is a hash of (scene key, counter), so no state is kept."""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

# Constants of the counter-based hash (lowbias32, C. Wellons) and the salts that separate its uses.
_M1 = wp.constant(wp.uint32(0x7FEB352D))
# Literals above 2**31 are emitted as int32 by Warp's code generator (with a compiler warning): build them from halves.
_M2_LOW = wp.constant(wp.uint32(0x046CA68B))  # 0x846CA68B without its top bit
_SALT_EPISODE = wp.constant(wp.uint32(0x68E31DA4))
_SALT_COUNTER = wp.constant(wp.uint32(0x35297A4D))
_INV_2_32 = wp.constant(wp.float64(2.3283064365386963e-10))  # 2**-32

# Counters of the draws made from a scene key (positions use CTR_POSITION + 2 * (attempt * N + i) + axis).
CTR_BORDER = wp.constant(0)  # 4 draws: top, left, bottom, right
CTR_BAR = wp.constant(4)
CTR_STRUCK = wp.constant(5)
CTR_SPEED = wp.constant(6)
CTR_ANGLE = wp.constant(7)
CTR_POSITION = wp.constant(8)


@wp.func
def hash_u32(x: wp.uint32) -> wp.uint32:
    """A bijective 32-bit integer hash with good avalanche: the core of all randomness here."""
    x = x ^ (x >> wp.uint32(16))
    x = x * _M1
    x = x ^ (x >> wp.uint32(15))
    x = x * (_M2_LOW | (wp.uint32(1) << wp.uint32(31)))
    x = x ^ (x >> wp.uint32(16))
    return x


@wp.func
def scene_key(seed: wp.uint32, stream: wp.uint32, index: wp.int64, episode: wp.int32) -> wp.uint32:
    """The key of one scene: a pure function of (dataset seed, split stream, scene index, episode)."""
    lo = wp.uint32(index & wp.int64(0xFFFFFFFF))
    hi = wp.uint32(index >> wp.int64(32))
    h = hash_u32(wp.uint32(episode) ^ _SALT_EPISODE)
    h = hash_u32(hi ^ h)
    h = hash_u32(lo ^ h)
    h = hash_u32(stream ^ h)
    return hash_u32(seed ^ h)


@wp.func
def uniform01(key: wp.uint32, counter: wp.int32) -> wp.float64:
    """The counter-th uniform draw in [0, 1) of a scene (32-bit resolution)."""
    h = hash_u32(key ^ hash_u32(wp.uint32(counter) ^ _SALT_COUNTER))
    return wp.float64(h) * _INV_2_32


@wp.func
def uniform_int(key: wp.uint32, counter: wp.int32, lo: wp.int32, hi: wp.int32) -> wp.int32:
    """An integer uniform in the inclusive range [lo, hi]."""
    n = hi - lo + 1
    k = wp.int32(uniform01(key, counter) * wp.float64(n))
    return lo + wp.min(k, n - 1)
