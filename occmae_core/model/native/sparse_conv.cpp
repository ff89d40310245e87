// Sparse 3D convolution kernels for occmae's CPU inference path (occmae_core/model/native.py builds and loads this
// file; occmae_core/model/fast_encoder.py calls it). Plain C ABI over raw buffers, no PyTorch headers: it compiles
// in about a second and links nothing but libstdc++ and pthreads.
//
// Coordinates are int32 (b, z, y, x) rows. A neighbour table is (M_out, K) int32: the input row each kernel tap
// reads, or M_in where that input voxel is absent. Weights are spconv's KRSC layout regrouped per tap:
// float32 [K][C_in][C_out]; bfloat16 [K][C_in / 2][C_out][2] (pairs of input channels interleaved, the operand
// layout of AVX-512-BF16's dot product).
//
// The convolution skips the absent taps (the PyTorch gather-GEMM multiplies a zero row for each) and keeps the
// arithmetic dense where it is: per block of output rows and per tap, the weights of that tap stay in L1 while
// up to four present (output, input) pairs share every weight load.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <utility>
#include <vector>

#include <immintrin.h>
#include <omp.h>

namespace {

// ---------------------------------------------------------------- voxel hash: (b, z, y, x) -> row
struct VoxelHash {
    std::vector<int64_t> keys;
    std::vector<int32_t> rows;
    uint64_t mask = 0;
    int shift = 64;

    static int64_t key(int32_t b, int32_t z, int32_t y, int32_t x) {
        return ((int64_t(b) << 48) | (int64_t(z) << 32) | (int64_t(y) << 16) | int64_t(x));
    }
    // Fibonacci hashing: the top bits of the product mix every bit of the key
    uint64_t slot(int64_t k) const { return (uint64_t(k) * 0x9E3779B97F4A7C15ull) >> shift; }

    // Room for up to `m` keys at a load factor of at most one half.
    explicit VoxelHash(int64_t m) {
        uint64_t cap = 64;
        shift = 58;
        while (cap < uint64_t(2 * m)) cap <<= 1, --shift;
        keys.assign(cap, -1);
        rows.assign(cap, 0);
        mask = cap - 1;
    }
    // Inserts k -> row unless k is there already; returns whether it was new.
    bool insert(int64_t k, int32_t row) {
        uint64_t s = slot(k);
        while (keys[s] != -1) {
            if (keys[s] == k) return false;
            s = (s + 1) & mask;
        }
        keys[s] = k;
        rows[s] = row;
        return true;
    }
    int32_t find(int64_t k, int32_t missing) const {
        uint64_t s = slot(k);
        while (true) {
            int64_t here = keys[s];
            if (here == k) return rows[s];
            if (here == -1) return missing;
            s = (s + 1) & mask;
        }
    }
};

// (b, z, y, x) -> row on a grid of shape (nz, ny, nx): a dense table where the grid has at most DENSE_CELLS cells
// (batch included; neighbouring voxels then share cache lines), the hash otherwise (occ_set_dense_cells: tests).
int64_t DENSE_CELLS = int64_t(1) << 24;

struct VoxelIndex {
    int64_t nz, ny, nx, cells = 0;
    int32_t missing;
    const int32_t* coords;
    int64_t m;
    std::vector<int32_t>* dense = nullptr;  // this thread's table, -1 where no voxel; reset on destruction
    VoxelHash hash;

    VoxelIndex(const int32_t* coords_, int64_t m_, const int32_t* shape)
        : nz(shape[0]), ny(shape[1]), nx(shape[2]), missing(int32_t(m_)), coords(coords_), m(m_), hash(0) {
        int32_t batches = 0;
        for (int64_t i = 0; i < m; ++i) batches = std::max(batches, coords[4 * i] + 1);
        cells = int64_t(batches) * nz * ny * nx;
        if (cells <= DENSE_CELLS) {
            // kept between calls and reset voxel by voxel: filling the whole grid anew costs more than the lookups
            static thread_local std::vector<int32_t> table;
            if (int64_t(table.size()) < cells) table.assign(size_t(cells), -1);
            dense = &table;
            for (int64_t i = 0; i < m; ++i)
                if (inside(coords + 4 * i)) (*dense)[cell(coords + 4 * i)] = int32_t(i);
        } else {
            hash = VoxelHash(m);
            for (int64_t i = 0; i < m; ++i) {
                const int32_t* c = coords + 4 * i;
                if (inside(c)) hash.insert(VoxelHash::key(c[0], c[1], c[2], c[3]), int32_t(i));
            }
        }
    }
    ~VoxelIndex() {
        if (dense)
            for (int64_t i = 0; i < m; ++i)
                if (inside(coords + 4 * i)) (*dense)[cell(coords + 4 * i)] = -1;
    }
    // A voxel off the grid is left out (no in-grid lookup can reach it), and so never written outside the table.
    bool inside(const int32_t* c) const {
        return c[0] >= 0 && c[1] >= 0 && c[1] < nz && c[2] >= 0 && c[2] < ny && c[3] >= 0 && c[3] < nx;
    }
    VoxelIndex(const VoxelIndex&) = delete;
    VoxelIndex& operator=(const VoxelIndex&) = delete;

    int64_t cell(const int32_t* c) const { return ((c[0] * nz + c[1]) * ny + c[2]) * nx + c[3]; }
    // Row of an in-grid voxel, `missing` where it is absent.
    int32_t find(int32_t b, int32_t z, int32_t y, int32_t x) const {
        if (dense) {
            int64_t at = ((b * nz + z) * ny + y) * nx + x;
            int32_t row = at < cells ? (*dense)[at] : -1;
            return row < 0 ? missing : row;
        }
        return hash.find(VoxelHash::key(b, z, y, x), missing);
    }
};

// body(begin, end) over `threads` contiguous parts of 0 .. n. OpenMP, because loaded into a process that has
// imported torch, this library binds to torch's own libgomp (same soname) and so shares its thread pool: separate
// threads would compete for the cores with torch's workers, which spin for a while after each of its operations.
template <class F>
void parallel_rows(int64_t n, int threads, F&& body) {
    threads = int(std::max<int64_t>(1, std::min<int64_t>(threads, n / 512)));
    if (threads <= 1) {
        body(int64_t(0), n);
        return;
    }
#pragma omp parallel num_threads(threads)
    {
        const int64_t parts = omp_get_num_threads(), step = (n + parts - 1) / parts, t = omp_get_thread_num();
        body(std::min(n, t * step), std::min(n, (t + 1) * step));
    }
}

// ---------------------------------------------------------------- convolution, per block of output rows
constexpr int64_t CHUNK = 128;  // output rows per block: their f32 accumulators (<= 64 KB at C_out 128) stay hot

// One tap's contribution for up to R present pairs: acc[o_r] += x[j_r] @ w_t. C_OUT a multiple of 16.
#ifdef __AVX512F__
// R rows of V accumulator vectors in registers, loaded from and stored back to the block's f32 rows
template <int R, int V>
inline void load_rows(__m512 (&a)[R][V], float* const* acc) {
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < V; ++v) a[r][v] = _mm512_loadu_ps(acc[r] + 16 * v);
}
template <int R, int V>
inline void store_rows(const __m512 (&a)[R][V], float* const* acc) {
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < V; ++v) _mm512_storeu_ps(acc[r] + 16 * v, a[r][v]);
}

template <int C_OUT, int R>
inline void tap_f32(const float* __restrict x, int c_in, const float* __restrict wt, const int32_t* j,
                    float* const* acc) {
    constexpr int V = C_OUT / 16;
    __m512 a[R][V];
    load_rows(a, acc);
    const float* xr[R];
    for (int r = 0; r < R; ++r) xr[r] = x + int64_t(j[r]) * c_in;
    for (int ci = 0; ci < c_in; ++ci) {
        __m512 w[V];
        for (int v = 0; v < V; ++v) w[v] = _mm512_loadu_ps(wt + int64_t(ci) * C_OUT + 16 * v);
        for (int r = 0; r < R; ++r) {
            __m512 s = _mm512_set1_ps(xr[r][ci]);
            for (int v = 0; v < V; ++v) a[r][v] = _mm512_fmadd_ps(s, w[v], a[r][v]);
        }
    }
    store_rows(a, acc);
}

#else  // no AVX-512: plain loops, which the compiler vectorizes for what the processor has
template <int C_OUT, int R>
inline void tap_f32(const float* __restrict x, int c_in, const float* __restrict wt, const int32_t* j,
                    float* const* acc) {
    for (int r = 0; r < R; ++r) {
        const float* xr = x + int64_t(j[r]) * c_in;
        float* a = acc[r];
        for (int ci = 0; ci < c_in; ++ci)
            for (int c = 0; c < C_OUT; ++c) a[c] += xr[ci] * wt[int64_t(ci) * C_OUT + c];
    }
}
#endif

#ifdef __AVX512BF16__
template <int C_OUT, int R>
inline void tap_bf16(const uint16_t* __restrict x, int c_in, const uint16_t* __restrict wt, const int32_t* j,
                     float* const* acc) {
    constexpr int V = C_OUT / 16;
    __m512 a[R][V];
    load_rows(a, acc);
    const uint16_t* xr[R];
    for (int r = 0; r < R; ++r) xr[r] = x + int64_t(j[r]) * c_in;
    for (int p = 0; p < c_in / 2; ++p) {
        __m512bh w[V];
        for (int v = 0; v < V; ++v)
            w[v] = (__m512bh)_mm512_loadu_si512(wt + (int64_t(p) * C_OUT + 16 * v) * 2);
        for (int r = 0; r < R; ++r) {
            int32_t pair;
            std::memcpy(&pair, xr[r] + 2 * p, 4);
            __m512bh s = (__m512bh)_mm512_set1_epi32(pair);
            for (int v = 0; v < V; ++v) a[r][v] = _mm512_dpbf16_ps(a[r][v], s, w[v]);
        }
    }
    store_rows(a, acc);
}
#endif

inline uint16_t to_bf16(float f) {  // round to nearest even, as torch's float -> bfloat16
    uint32_t u;
    std::memcpy(&u, &f, 4);
    if ((u & 0x7fffffff) > 0x7f800000) return uint16_t((u >> 16) | 0x40);  // NaN stays NaN
    u += 0x7fff + ((u >> 16) & 1);
    return uint16_t(u >> 16);
}

// out[o] = act(bias + sum over present taps t of x[nbr[o, t]] @ w[t]), T the element type of x, w and out.
template <class T, int C_OUT, void (*TAP1)(const T*, int, const T*, const int32_t*, float* const*),
          void (*TAP4)(const T*, int, const T*, const int32_t*, float* const*)>
void conv(const T* x, int64_t n_in, int c_in, const int32_t* nbr, int64_t m, int k, const T* w, const float* bias,
          int relu, T* out, int threads) {
    const int64_t w_tap = int64_t(c_in) * C_OUT;  // elements per tap (bf16: c_in / 2 pairs of 2 per column)
    parallel_rows(m, threads, [&](int64_t begin, int64_t end) {
        std::vector<float> acc(CHUNK * C_OUT);
        std::vector<int32_t> po(CHUNK), pj(CHUNK);
        for (int64_t o0 = begin; o0 < end; o0 += CHUNK) {
            const int64_t rows = std::min(CHUNK, end - o0);
            for (int64_t r = 0; r < rows; ++r) std::memcpy(&acc[r * C_OUT], bias, C_OUT * sizeof(float));
            for (int t = 0; t < k; ++t) {
                int64_t n = 0;
                for (int64_t r = 0; r < rows; ++r) {
                    int32_t j = nbr[(o0 + r) * k + t];
                    // n_in marks an absent voxel; the unsigned compare also keeps any other bad row out of x
                    if (uint32_t(j) < uint64_t(n_in)) po[n] = int32_t(r), pj[n++] = j;
                }
                const T* wt = w + t * w_tap;
                int64_t i = 0;
                for (; i + 4 <= n; i += 4) {
                    float* dst[4] = {&acc[po[i] * C_OUT], &acc[po[i + 1] * C_OUT], &acc[po[i + 2] * C_OUT],
                                     &acc[po[i + 3] * C_OUT]};
                    TAP4(x, c_in, wt, &pj[i], dst);
                }
                for (; i < n; ++i) {
                    float* dst[1] = {&acc[po[i] * C_OUT]};
                    TAP1(x, c_in, wt, &pj[i], dst);
                }
            }
            for (int64_t r = 0; r < rows; ++r) {
                const float* a = &acc[r * C_OUT];
                T* dst = out + (o0 + r) * C_OUT;
                for (int c = 0; c < C_OUT; ++c) {
                    float v = relu && a[c] < 0.f ? 0.f : a[c];
                    if constexpr (sizeof(T) == 4) dst[c] = v;
                    else dst[c] = to_bf16(v);
                }
            }
        }
    });
}

template <class T>
using ConvFn = void (*)(const T*, int64_t, int, const int32_t*, int64_t, int, const T*, const float*, int, T*, int);

// A kernel family: Family<C>::fn is the convolution for C output channels.
template <int C>
struct F32 {
    static constexpr ConvFn<float> fn = conv<float, C, tap_f32<C, 1>, tap_f32<C, 4>>;
};
#ifdef __AVX512BF16__
template <int C>
struct BF16 {
    static constexpr ConvFn<uint16_t> fn = conv<uint16_t, C, tap_bf16<C, 1>, tap_bf16<C, 4>>;
};
#endif

// The family's kernel for c_out output channels (16, 32, 64, 128), or nullptr.
template <class T, template <int> class Family>
ConvFn<T> pick(int c_out) {
    switch (c_out) {
        case 16: return Family<16>::fn;
        case 32: return Family<32>::fn;
        case 64: return Family<64>::fn;
        case 128: return Family<128>::fn;
        default: return nullptr;
    }
}

}  // namespace

extern "C" {

// 1 where this build has the bfloat16 kernels (compiled for a processor with AVX-512-BF16), else 0.
int occ_has_bf16() {
#ifdef __AVX512BF16__
    return 1;
#else
    return 0;
#endif
}

// Sets the largest grid (cells, batch included) that gets a dense table; returns the previous limit.
int64_t occ_set_dense_cells(int64_t cells) {
    int64_t was = DENSE_CELLS;
    DENSE_CELLS = cells;
    return was;
}

// Whether a convolution with c_out output channels has a kernel here (1) or not (0).
int occ_supports(int c_out) { return pick<float, F32>(c_out) != nullptr; }

// Neighbour table of a convolution: nbr[o * K + t] = the row of input voxel out_coords[o] * stride - padding +
// tap t (taps in kz, ky, kx order, K = kz * ky * kx), or m_in where that voxel is absent or off the input grid
// shape (nz, ny, nx). A submanifold convolution passes its own coordinates as both, stride 1, padding kernel / 2.
void occ_conv_map(const int32_t* in_coords, int64_t m_in, const int32_t* out_coords, int64_t m_out,
                  const int32_t* shape, const int32_t* kernel, const int32_t* stride, const int32_t* padding,
                  int32_t* nbr, int threads) {
    VoxelIndex index(in_coords, m_in, shape);
    const int k = kernel[0] * kernel[1] * kernel[2];
    parallel_rows(m_out, threads, [&](int64_t begin, int64_t end) {
        for (int64_t o = begin; o < end; ++o) {
            const int32_t* c = out_coords + 4 * o;
            int32_t* row = nbr + o * k;
            int t = 0;
            for (int dz = 0; dz < kernel[0]; ++dz) {
                int32_t z = c[1] * stride[0] - padding[0] + dz;
                for (int dy = 0; dy < kernel[1]; ++dy) {
                    int32_t y = c[2] * stride[1] - padding[1] + dy;
                    for (int dx = 0; dx < kernel[2]; ++dx, ++t) {
                        int32_t x = c[3] * stride[2] - padding[2] + dx;
                        bool inside = z >= 0 && z < shape[0] && y >= 0 && y < shape[1] && x >= 0 && x < shape[2];
                        row[t] = inside ? index.find(c[0], z, y, x) : int32_t(m_in);
                    }
                }
            }
        }
    });
}

// Output voxels of a regular (strided) sparse convolution: every output of grid out_shape that some tap reaches
// from an input voxel, sorted by (b, z, y, x). Writes up to m_in * K rows of 4 into out_coords; returns the count.
int64_t occ_strided_outputs(const int32_t* in_coords, int64_t m_in, const int32_t* out_shape, const int32_t* kernel,
                            const int32_t* stride, const int32_t* padding, int32_t* out_coords) {
    const int64_t nz = out_shape[0], ny = out_shape[1], nx = out_shape[2];
    int32_t batches = 0;
    for (int64_t i = 0; i < m_in; ++i) batches = std::max(batches, in_coords[4 * i] + 1);
    const int64_t cells = int64_t(batches) * nz * ny * nx;
    // visit(b, z, y, x) for every output some tap reaches from an input voxel (with repeats)
    auto each_output = [&](auto&& visit) {
        for (int64_t i = 0; i < m_in; ++i) {
            const int32_t* c = in_coords + 4 * i;
            for (int dz = 0; dz < kernel[0]; ++dz) {
                int32_t z = c[1] + padding[0] - dz;  // o * stride = i + padding - tap
                if (z < 0 || z % stride[0] || z / stride[0] >= nz) continue;
                for (int dy = 0; dy < kernel[1]; ++dy) {
                    int32_t y = c[2] + padding[1] - dy;
                    if (y < 0 || y % stride[1] || y / stride[1] >= ny) continue;
                    for (int dx = 0; dx < kernel[2]; ++dx) {
                        int32_t x = c[3] + padding[2] - dx;
                        if (x < 0 || x % stride[2] || x / stride[2] >= nx) continue;
                        visit(c[0], z / stride[0], y / stride[1], x / stride[2]);
                    }
                }
            }
        }
    };
    int64_t n = 0;
    if (cells <= DENSE_CELLS) {  // mark the grid, then read it in order: sorted and unique without a sort
        std::vector<uint8_t> hit(size_t(cells), 0);
        each_output([&](int32_t b, int32_t z, int32_t y, int32_t x) { hit[((b * nz + z) * ny + y) * nx + x] = 1; });
        for (int64_t at = 0; at < cells; ++at) {
            if (!hit[at]) continue;
            int32_t* o = out_coords + 4 * n++;
            o[0] = int32_t(at / (nz * ny * nx)), o[1] = int32_t(at / (ny * nx) % nz);
            o[2] = int32_t(at / nx % ny), o[3] = int32_t(at % nx);
        }
        return n;
    }
    std::vector<int64_t> keys;
    VoxelHash seen(m_in * 4);
    each_output([&](int32_t b, int32_t z, int32_t y, int32_t x) {
        int64_t key = VoxelHash::key(b, z, y, x);
        if (seen.insert(key, 0)) keys.push_back(key);
    });
    std::sort(keys.begin(), keys.end());
    for (int64_t key : keys) {
        int32_t* o = out_coords + 4 * n++;
        o[0] = int32_t(key >> 48), o[1] = int32_t((key >> 32) & 0xffff);
        o[2] = int32_t((key >> 16) & 0xffff), o[3] = int32_t(key & 0xffff);
    }
    return n;
}

// out (m, c_out) = act(bias + sum over present taps of x[nbr] @ w), float32. Returns 0, or -1 for an unsupported
// c_out (a multiple of 16 up to 128: 16, 32, 64, 128).
int occ_conv_f32(const float* x, int64_t n_in, int c_in, const int32_t* nbr, int64_t m, int k, const float* w,
                 const float* bias, int c_out, int relu, float* out, int threads) {
    ConvFn<float> fn = pick<float, F32>(c_out);
    if (!fn) return -1;
    fn(x, n_in, c_in, nbr, m, k, w, bias, relu, out, threads);
    return 0;
}

// As occ_conv_f32 in bfloat16 (x, w and out as raw uint16 bfloat16; c_in even; float32 accumulation and bias).
// Returns -2 where this build has no bfloat16 kernels.
int occ_conv_bf16(const uint16_t* x, int64_t n_in, int c_in, const int32_t* nbr, int64_t m, int k, const uint16_t* w,
                  const float* bias, int c_out, int relu, uint16_t* out, int threads) {
#ifdef __AVX512BF16__
    ConvFn<uint16_t> fn = pick<uint16_t, BF16>(c_out);
    if (!fn) return -1;
    if (c_in % 2) return -3;
    fn(x, n_in, c_in, nbr, m, k, w, bias, relu, out, threads);
    return 0;
#else
    (void)x, (void)n_in, (void)c_in, (void)nbr, (void)m, (void)k, (void)w, (void)bias, (void)c_out, (void)relu,
        (void)out, (void)threads;
    return -2;
#endif
}

// logits [B, nz, ny, nx] += at every visible voxel's 27 neighbours the voxel's values: for voxel m at (b, z, y, x)
// and tap t = (oz + 1) * 9 + (oy + 1) * 3 + (ox + 1), offsets in -1 .. 1, values[m, t] goes to (z - oz, y - oy,
// x - ox) where that lies in the grid below `height` layers. Serial: the scattered adds would race.
void occ_shortcut_add(float* logits, int32_t nz, int32_t ny, int32_t nx, int32_t height, const int32_t* coords,
                      int64_t m, const float* values) {
    for (int64_t i = 0; i < m; ++i) {
        const int32_t* c = coords + 4 * i;
        const float* v = values + 27 * i;
        for (int oz = -1; oz <= 1; ++oz) {
            const int32_t z = c[1] - oz;
            if (z < 0 || z >= height) continue;
            for (int oy = -1; oy <= 1; ++oy) {
                const int32_t y = c[2] - oy;
                if (y < 0 || y >= ny) continue;
                float* row = logits + ((int64_t(c[0]) * nz + z) * ny + y) * nx;
                const float* vt = v + (oz + 1) * 9 + (oy + 1) * 3;
                for (int ox = -1; ox <= 1; ++ox) {
                    const int32_t x = c[3] - ox;
                    if (x >= 0 && x < nx) row[x] += vt[ox + 1];
                }
            }
        }
    }
}

}  // extern "C"

namespace {

constexpr int MAX_V = 10;

struct Tap {  // one (tz, ty, j) contribution to a phase row
    const float* src;  // x[0, iz, iy, -j]: add ci * volume for channel ci
    int64_t w;         // index of w[0, co, tz, ty, tx]: add ci * w_ci
    int j;
};

#ifdef __AVX512F__
// acc_out[a - a0] for a in a0 .. a0 + 16 V - 1 of one phase row
template <int V>
void phase_row(const Tap* taps, int n_taps, int c_in, int64_t volume, const float* w, int64_t w_ci, int x_in, int a0,
               float* acc_out) {
    __m512 acc[V];
    for (int v = 0; v < V; ++v) acc[v] = _mm512_setzero_ps();
    for (int t = 0; t < n_taps; ++t) {
        __mmask16 mask[V];  // lanes a of vector v with 0 <= a - j < x_in
        for (int v = 0; v < V; ++v) {
            const int lo = taps[t].j - a0 - 16 * v, hi = x_in + taps[t].j - a0 - 16 * v;
            const uint32_t upto = hi >= 16 ? 0xffffu : hi <= 0 ? 0u : (1u << hi) - 1;
            const uint32_t from = lo <= 0 ? 0xffffu : lo >= 16 ? 0u : ~((1u << lo) - 1) & 0xffffu;
            mask[v] = __mmask16(upto & from);
        }
        const float* src = taps[t].src + a0;
        const float* wp = w + taps[t].w;
        for (int ci = 0; ci < c_in; ++ci, src += volume, wp += w_ci) {
            const __m512 wv = _mm512_set1_ps(*wp);
            for (int v = 0; v < V; ++v)
                acc[v] = _mm512_fmadd_ps(wv, _mm512_maskz_loadu_ps(mask[v], src + 16 * v), acc[v]);
        }
    }
    for (int v = 0; v < V; ++v) _mm512_storeu_ps(acc_out + 16 * v, acc[v]);
}

using PhaseRow = void (*)(const Tap*, int, int, int64_t, const float*, int64_t, int, int, float*);
template <int... Vs>
PhaseRow pick_phase_row(int v, std::integer_sequence<int, Vs...>) {
    PhaseRow table[] = {phase_row<Vs + 1>...};
    return v >= 1 && v <= int(sizeof...(Vs)) ? table[v - 1] : nullptr;
}
#endif

}  // namespace

extern "C" {

// Dense transposed 3D convolution, float32, one sample: x [C_in, Z, Y, X], w [C_in, C_out, kz, ky, kx] (PyTorch's
// ConvTranspose3d layout), out [C_out, Zo, Yo, Xo] with Zo = (Z - 1) * sz - pz + kz + opz etc. (output padding
// folded into the sizes the caller passes). Per output row (c_out, zo, yo) and x phase r = (xo + px) % sx, the
// output at xo = a * sx + r - px is the sum over input channels, z and y taps and j of x[ci, iz, iy, a - j] *
// w[ci, co, tz, ty, r + sx * j]: multiply-adds over contiguous input rows and no scatter. With AVX-512 a phase row
// goes in segments of up to 16 * MAX_V values, each held in registers through every tap and channel (masked loads
// at the row's ends).
// Returns 0, or -1 where an output row is longer than the kernel's buffer (4096).
int occ_conv_transpose3d_f32(const float* x, int c_in, int z_in, int y_in, int x_in, const float* w, const float* bias,
                             int c_out, const int32_t* kernel, const int32_t* stride, const int32_t* padding,
                             int z_out, int y_out, int x_out, int relu, float* out, int threads) {
    constexpr int ROW = 4096;
    const int kz = kernel[0], ky = kernel[1], kx = kernel[2];
    const int sz = stride[0], sy = stride[1], sx = stride[2];
    const int pz = padding[0], py = padding[1], px = padding[2];
    const int64_t plane = int64_t(y_in) * x_in, volume = int64_t(z_in) * plane;
    const int64_t w_ci = int64_t(c_out) * kz * ky * kx, w_co = int64_t(kz) * ky * kx;
    const int phase_len = (x_out + px) / sx + 1;  // a = (xo + px) / sx runs over 0 .. phase_len - 1
    if (phase_len > ROW) return -1;
#ifdef __AVX512F__
    // a phase row in segments of MAX_V vectors, the last one shorter
    const int vectors = (phase_len + 15) / 16, tail = vectors % MAX_V;
    const PhaseRow full = pick_phase_row(MAX_V, std::make_integer_sequence<int, MAX_V>{});
    const PhaseRow last = tail ? pick_phase_row(tail, std::make_integer_sequence<int, MAX_V>{}) : nullptr;
#endif
    const int64_t rows = int64_t(c_out) * z_out * y_out;
    parallel_rows(rows, threads, [&](int64_t begin, int64_t end) {
        std::vector<float> acc(ROW + 16 * MAX_V);
        std::vector<Tap> taps(size_t(kz) * ky * kx);
        for (int64_t row = begin; row < end; ++row) {
            const int co = int(row / (int64_t(z_out) * y_out));
            const int zo = int(row / y_out % z_out), yo = int(row % y_out);
            float* dst = out + row * x_out;
            for (int xo = 0; xo < x_out; ++xo) dst[xo] = bias ? bias[co] : 0.f;
            for (int r = 0; r < sx; ++r) {
                int n_taps = 0;
                for (int tz = (zo + pz) % sz; tz < kz; tz += sz) {
                    const int iz = (zo + pz - tz) / sz;
                    if (iz < 0 || iz >= z_in) continue;
                    for (int ty = (yo + py) % sy; ty < ky; ty += sy) {
                        const int iy = (yo + py - ty) / sy;
                        if (iy < 0 || iy >= y_in) continue;
                        for (int j = 0; r + sx * j < kx; ++j)
                            taps[n_taps++] = {x + iz * plane + int64_t(iy) * x_in - j,
                                              co * w_co + (tz * ky + ty) * kx + r + sx * j, j};
                    }
                }
                if (!n_taps) continue;
#ifdef __AVX512F__
                int a0 = 0;
                for (int seg = 0; seg < vectors / MAX_V; ++seg, a0 += 16 * MAX_V)
                    full(taps.data(), n_taps, c_in, volume, w, w_ci, x_in, a0, acc.data() + a0);
                if (last) last(taps.data(), n_taps, c_in, volume, w, w_ci, x_in, a0, acc.data() + a0);
#else
                {
                    std::fill(acc.begin(), acc.begin() + phase_len, 0.f);
                    for (int t = 0; t < n_taps; ++t) {
                        // acc[a] += x[ci, iz, iy, a - j] for a - j in 0 .. x_in - 1
                        const int a0 = taps[t].j, a1 = std::min(phase_len, x_in + taps[t].j);
                        for (int ci = 0; ci < c_in; ++ci) {
                            const float wv = w[ci * w_ci + taps[t].w];
                            const float* src = taps[t].src + ci * volume;
                            float* __restrict a = acc.data();
                            for (int k = a0; k < a1; ++k) a[k] += wv * src[k];
                        }
                    }
                }
#endif
                // xo = a * sx + r - px for the a whose xo lies in 0 .. x_out - 1
                for (int a = (px - r + sx - 1) / sx; a < phase_len; ++a) {
                    const int xo = a * sx + r - px;
                    if (xo >= x_out) break;
                    dst[xo] += acc[a];
                }
            }
            if (relu)
                for (int xo = 0; xo < x_out; ++xo) dst[xo] = dst[xo] < 0.f ? 0.f : dst[xo];
        }
    });
    return 0;
}

}  // extern "C"
