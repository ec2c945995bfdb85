"""Native copies of the one-pass render: memset, float fill and a row copy with streaming stores (x86).

Warp has no memset or non-temporal store of its own; these wp.func_native snippets are C++ in the generated module,
with a plain loop where the module is built for CUDA.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (long long k = 0; k < n; ++k) ((unsigned char*)dst.data)[offset + k] = (unsigned char)value;
#else
memset((unsigned char*)dst.data + offset, value, (size_t)n);
#endif
""")
def fill_bytes(dst: wp.array(dtype=wp.uint8), offset: wp.int64, value: wp.int32, n: wp.int64):
    """dst[offset : offset + n] = value (bytes)."""
    ...


@wp.func_native("""
float* p = (float*)dst.data + offset;
for (long long k = 0; k < n; ++k) p[k] = value;
""")
def fill_floats(dst: wp.array(dtype=wp.uint8), offset: wp.int64, value: wp.float32, n: wp.int64):
    """Floats offset .. offset + n - 1 of the float32 buffer whose bytes dst views = value."""
    ...


@wp.func_native("""
unsigned char* d = (unsigned char*)dst.data + (long long)row * (long long)dst.strides[0];
const unsigned char* s = (const unsigned char*)src.data + src_offset;
#if defined(__CUDA_ARCH__)
for (long long k = 0; k < n; ++k) d[k] = s[k];
#elif defined(__x86_64__) || defined(_M_X64)
if (streaming == 0 || n < 64) {
    memcpy(d, s, (size_t)n);
} else {
    // Plain stores up to a 16-byte boundary of d, streaming 16-byte stores for the middle, plain for the tail.
    typedef long long v2i __attribute__((vector_size(16)));
    long long head = (16 - ((long long)(unsigned long long)d & 15)) & 15;
    memcpy(d, s, (size_t)head);
    long long body = (n - head) & ~15LL;
    for (long long k = head; k < head + body; k += 16) {
        v2i x;
        memcpy(&x, s + k, 16);
        __builtin_nontemporal_store(x, (v2i*)(d + k));
    }
    memcpy(d + head + body, s + head + body, (size_t)(n - head - body));
    // Streaming stores are weakly ordered: fence them before anyone (this thread included) reads the buffer.
    __builtin_ia32_sfence();
}
#else
memcpy(d, s, (size_t)n);
#endif
""")
def copy_bytes(
    dst: wp.array2d(dtype=wp.uint8),
    row: wp.int32,
    src: wp.array(dtype=wp.uint8),
    src_offset: wp.int64,
    n: wp.int64,
    streaming: wp.int32,
):
    """dst[row, :n] = src[src_offset : src_offset + n], with streaming stores if asked (x86).

    dst is 2-D (a row a frame) because Warp array dimensions are 32-bit: a dataset's frames exceed 2**31 bytes.
    """
    ...


@wp.func
def fill_run(dst: wp.array(dtype=wp.uint8), offset: wp.int64, n: wp.int64, value_u8: wp.int32, value_float: wp.float32,
             as_float: wp.int32):
    """Elements offset .. offset + n - 1 of dst = the value: bytes, or float32s of the float buffer dst views."""
    if n > wp.int64(0):
        if as_float != 0:
            fill_floats(dst, offset, value_float, n)
        else:
            fill_bytes(dst, offset, value_u8, n)
