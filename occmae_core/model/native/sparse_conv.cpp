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
// several present (output, input) pairs share every weight load, their accumulators held in registers.
//
// Two instruction sets: AVX-512 intrinsics (-march on a processor with AVX-512F; bfloat16 with AVX-512-BF16), and
// portable code on GCC's vector extensions for every other target, which the compiler lowers to AVX2 + FMA on
// x86-64-v3 and to NEON on aarch64. occ_isa() names the one a build has.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <utility>
#include <vector>

#include <omp.h>
#if defined(__AVX512F__) || defined(__AVX__)
#include <immintrin.h>
#endif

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

// body(begin, end) over contiguous parts of 0 .. n, on up to `threads` threads. OpenMP, because loaded into a
// process that has imported torch, this library binds to torch's own libgomp (same soname) and so shares its
// thread pool: separate threads would compete for the cores with torch's workers, which spin for a while after
// each of its operations. Up to eight parts per thread, handed out as threads finish: where another process
// shares a core (a driver, the bag player), the thread on it takes fewer parts, where one fixed half per thread
// made every parallel step wait for the slower core (measured: the encoder 36 -> 88 ms beside one busy core).
template <class F>
void parallel_rows(int64_t n, int threads, F&& body) {
    threads = int(std::max<int64_t>(1, std::min<int64_t>(threads, n / 512)));
    if (threads <= 1) {
        body(int64_t(0), n);
        return;
    }
    const int64_t parts = std::max<int64_t>(threads, std::min<int64_t>(n / 256, int64_t(threads) * 8));
    const int64_t step = (n + parts - 1) / parts;
#pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
    for (int64_t p = 0; p < parts; ++p) body(std::min(n, p * step), std::min(n, (p + 1) * step));
}

// ---------------------------------------------------------------- convolution, per block of output rows
constexpr int64_t CHUNK = 128;  // output rows per block: their f32 accumulators (<= 64 KB at C_out 128) stay hot
// present pairs per call of the float32 tap kernel, and output channels per call (0: all)
#ifdef __AVX512F__
constexpr int ISA_F32_ROWS = 4, ISA_F32_COLS = 0;
#else
constexpr int ISA_F32_ROWS = 6, ISA_F32_COLS = 16;
#endif

// Portable 8-lane vectors (one AVX2 register; two NEON registers), loaded and stored unaligned.
constexpr int W = 8;
typedef float vf __attribute__((vector_size(4 * W)));
typedef int32_t vi __attribute__((vector_size(4 * W)));  // lane indices for __builtin_shuffle
static_assert(W == 8, "the shuffles of conv_transpose3d_packed name 8 lanes");
inline vf vload(const float* p) {
    vf v;
    std::memcpy(&v, p, sizeof v);
    return v;
}
inline void vstore(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
// a store past the caches where the processor has one (x86's streaming store), for output that the next caches
// would only be evicted for; p 32-byte aligned
inline void vstream(float* p, vf v) {
#ifdef __AVX__
    _mm256_stream_ps(p, (__m256)v);
#else
    vstore(p, v);
#endif
}

// One tap's contribution for R present pairs: acc[o_r] += x[j_r] @ w_t over a tile of the output channels (all
// C_OUT of them with AVX-512, 16 in the portable code), w_t and acc[r] pointing at the tile's first column.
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

#else  // portable vectors: GCC lowers them to AVX2 + FMA (x86-64-v3) or NEON (aarch64)
// One tile of 16 output channels (of C_OUT, the weights' row length) for R <= 6 rows: 12 accumulators, 2 weight
// vectors and a broadcast fit the 16 registers of AVX2 (NEON has 32 for the same 8-lane vectors, two each).
template <int C_OUT, int R>
inline void tap_f32(const float* __restrict x, int c_in, const float* __restrict wt, const int32_t* j,
                    float* const* acc) {
    constexpr int V = 2;
    const float* xr[R];
    for (int r = 0; r < R; ++r) xr[r] = x + int64_t(j[r]) * c_in;
    vf a[R][V];
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < V; ++v) a[r][v] = vload(acc[r] + W * v);
    for (int ci = 0; ci < c_in; ++ci, wt += C_OUT) {
        vf w[V];
        for (int v = 0; v < V; ++v) w[v] = vload(wt + W * v);
        for (int r = 0; r < R; ++r) {
            const float s = xr[r][ci];
            for (int v = 0; v < V; ++v) a[r][v] += s * w[v];
        }
    }
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < V; ++v) vstore(acc[r] + W * v, a[r][v]);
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

// The tap kernel for n rows, 1 <= n <= R (K::tap<C_OUT, n>), chosen at run time.
template <class K, int C_OUT, int R, class T>
inline void tap_rows(int n, const T* x, int c_in, const T* wt, const int32_t* j, float* const* acc) {
    if constexpr (R > 1)
        if (n < R) return tap_rows<K, C_OUT, R - 1>(n, x, c_in, wt, j, acc);
    K::template tap<C_OUT, R>(x, c_in, wt, j, acc);
}

// out[o] = act(bias + sum over present taps t of x[nbr[o, t]] @ w[t]). K is a kernel family: its element type T
// (of x, w and out), its group size K::ROWS (present pairs per call of its tap kernel) and K::tap<C_OUT, R>.
template <class K, int C_OUT>
void conv(const typename K::T* x, int64_t n_in, int c_in, const int32_t* nbr, int64_t m, int k,
          const typename K::T* w, const float* bias, int relu, typename K::T* out, int threads) {
    using T = typename K::T;
    constexpr int R = K::ROWS;
    const int64_t w_tap = int64_t(c_in) * C_OUT;  // elements per tap (bf16: c_in / 2 pairs of 2 per column)
    parallel_rows(m, threads, [&](int64_t begin, int64_t end) {
        std::vector<float> acc(CHUNK * C_OUT);
        std::vector<int32_t> po(CHUNK + 1), pj(CHUNK + 1);
        for (int64_t o0 = begin; o0 < end; o0 += CHUNK) {
            const int64_t rows = std::min(CHUNK, end - o0);
            for (int64_t r = 0; r < rows; ++r) std::memcpy(&acc[r * C_OUT], bias, C_OUT * sizeof(float));
            for (int t = 0; t < k; ++t) {
                int64_t n = 0;
                for (int64_t r = 0; r < rows; ++r) {  // branch-free: about half the taps are absent, unpredictably
                    const int32_t j = nbr[(o0 + r) * k + t];
                    po[n] = int32_t(r), pj[n] = j;
                    // n_in marks an absent voxel; the unsigned compare also keeps any other bad row out of x
                    n += uint32_t(j) < uint64_t(n_in);
                }
                // tile by tile, so that one tile's weights and accumulators stay in L1 through the groups
                for (int c0 = 0; c0 < C_OUT; c0 += K::template cols<C_OUT>()) {
                    const T* wt = w + t * w_tap + c0 * (sizeof(T) == 4 ? 1 : 2);
                    for (int64_t i = 0; i < n; i += R) {
                        const int here = int(std::min<int64_t>(R, n - i));
                        float* dst[R];
                        for (int r = 0; r < here; ++r) dst[r] = &acc[po[i + r] * C_OUT + c0];
                        tap_rows<K, C_OUT, R>(here, x, c_in, wt, &pj[i], dst);
                    }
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

// Kernel families. AVX-512 holds a row's C_OUT / 16 vectors for 4 rows; the portable tile holds 16 channels for
// 6 rows (16 registers on AVX2).
struct F32Kernels {
    using T = float;
    static constexpr int ROWS = ISA_F32_ROWS;
    template <int C>
    static constexpr int cols() { return ISA_F32_COLS ? ISA_F32_COLS : C; }
    template <int C, int R>
    static void tap(const float* x, int c_in, const float* w, const int32_t* j, float* const* acc) {
        tap_f32<C, R>(x, c_in, w, j, acc);
    }
};
#ifdef __AVX512BF16__
struct BF16Kernels {
    using T = uint16_t;
    static constexpr int ROWS = 4;
    template <int C>
    static constexpr int cols() { return C; }
    template <int C, int R>
    static void tap(const uint16_t* x, int c_in, const uint16_t* w, const int32_t* j, float* const* acc) {
        tap_bf16<C, R>(x, c_in, w, j, acc);
    }
};
#endif

// A kernel family: Family<C>::fn is the convolution for C output channels.
template <int C>
struct F32 {
    static constexpr ConvFn<float> fn = conv<F32Kernels, C>;
};
#ifdef __AVX512BF16__
template <int C>
struct BF16 {
    static constexpr ConvFn<uint16_t> fn = conv<BF16Kernels, C>;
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

// The instruction set this build's kernels use: "avx512-bf16", "avx512", "avx2" (AVX2 + FMA), "neon" (aarch64),
// or "portable" (the vector code on whatever the target has).
const char* occ_isa() {
#if defined(__AVX512BF16__)
    return "avx512-bf16";
#elif defined(__AVX512F__)
    return "avx512";
#elif defined(__AVX2__) && defined(__FMA__)
    return "avx2";
#elif defined(__aarch64__) && defined(__ARM_NEON)
    return "neon";
#else
    return "portable";
#endif
}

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
    // the geometry in locals: the int32 stores into nbr could alias the int32 arrays, which the compiler would
    // then read again after every store
    const int kz = kernel[0], ky = kernel[1], kx = kernel[2], k = kz * ky * kx;
    const int sz = stride[0], sy = stride[1], sx = stride[2], pz = padding[0], py = padding[1], px = padding[2];
    const uint32_t nz = uint32_t(shape[0]), ny = uint32_t(shape[1]), nx = uint32_t(shape[2]);
    const int32_t missing = int32_t(m_in);
    const int32_t* table = index.dense ? index.dense->data() : nullptr;
    const int64_t batches = index.dense ? index.cells / (int64_t(nz) * ny * nx) : 0;
    parallel_rows(m_out, threads, [&](int64_t begin, int64_t end) {
        for (int64_t o = begin; o < end; ++o) {
            const int32_t* c = out_coords + 4 * o;
            const int32_t b = c[0], z0 = c[1] * sz - pz, y0 = c[2] * sy - py, x0 = c[3] * sx - px;
            int32_t* row = nbr + o * k;
            const bool dense_row = table && b >= 0 && b < batches;
            for (int dz = 0; dz < kz; ++dz) {
                const int32_t z = z0 + dz;
                for (int dy = 0; dy < ky; ++dy, row += kx) {
                    const int32_t y = y0 + dy;
                    if (uint32_t(z) >= nz || uint32_t(y) >= ny) {  // the unsigned compare also rejects z, y < 0
                        for (int dx = 0; dx < kx; ++dx) row[dx] = missing;
                        continue;
                    }
                    if (dense_row) {  // one row of the table: kx neighbouring cells
                        const int32_t* cells = table + ((int64_t(b) * nz + z) * ny + y) * nx;
                        for (int dx = 0; dx < kx; ++dx) {
                            const int32_t x = x0 + dx;
                            const int32_t at = uint32_t(x) < nx ? cells[x] : -1;
                            row[dx] = at < 0 ? missing : at;
                        }
                    } else {
                        for (int dx = 0; dx < kx; ++dx) {
                            const int32_t x = x0 + dx;
                            row[dx] = uint32_t(x) < nx ? index.find(b, z, y, x) : missing;
                        }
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
    const int k[3] = {kernel[0], kernel[1], kernel[2]}, st[3] = {stride[0], stride[1], stride[2]};
    const int pad[3] = {padding[0], padding[1], padding[2]};
    const int64_t n[3] = {nz, ny, nx};
    int32_t batches = 0;
    for (int64_t i = 0; i < m_in; ++i) batches = std::max(batches, in_coords[4 * i] + 1);
    const int64_t cells = int64_t(batches) * nz * ny * nx;
    // visit(b, z, y, x) for every output some tap reaches from an input voxel (with repeats): on each axis the
    // outputs o with o * stride = i + padding - tap for a tap in 0 .. kernel - 1, i.e. o in lo .. hi
    auto each_output = [&](auto&& visit) {
        for (int64_t i = 0; i < m_in; ++i) {
            const int32_t* c = in_coords + 4 * i;
            int32_t lo[3], hi[3];
            bool any = true;
            for (int a = 0; a < 3; ++a) {
                const int32_t top = c[1 + a] + pad[a], bottom = top - k[a] + 1;  // o * stride in bottom .. top
                lo[a] = bottom <= 0 ? 0 : (bottom + st[a] - 1) / st[a];
                hi[a] = top < 0 ? -1 : int32_t(std::min<int64_t>(top / st[a], n[a] - 1));
                any = any && lo[a] <= hi[a];
            }
            if (!any) continue;
            for (int32_t z = lo[0]; z <= hi[0]; ++z)
                for (int32_t y = lo[1]; y <= hi[1]; ++y)
                    for (int32_t x = lo[2]; x <= hi[2]; ++x) visit(c[0], z, y, x);
        }
    };
    int64_t count = 0;
    if (cells <= DENSE_CELLS) {  // mark the grid, then read it in order: sorted and unique without a sort
        std::vector<uint8_t> hit(size_t(cells), 0);
        uint8_t* marks = hit.data();
        each_output([&](int32_t b, int32_t z, int32_t y, int32_t x) { marks[((b * nz + z) * ny + y) * nx + x] = 1; });
        for (int64_t at = 0; at < cells; ++at) {
            if (!marks[at]) {  // most of the grid is empty: skip it eight cells at a time
                uint64_t eight;
                while (at + 8 <= cells && (std::memcpy(&eight, marks + at, 8), eight == 0)) at += 8;
                if (at >= cells || !marks[at]) continue;
            }
            int32_t* o = out_coords + 4 * count++;
            o[0] = int32_t(at / (nz * ny * nx)), o[1] = int32_t(at / (ny * nx) % nz);
            o[2] = int32_t(at / nx % ny), o[3] = int32_t(at % nx);
        }
        return count;
    }
    std::vector<int64_t> keys;
    VoxelHash seen(m_in * 4);
    each_output([&](int32_t b, int32_t z, int32_t y, int32_t x) {
        int64_t key = VoxelHash::key(b, z, y, x);
        if (seen.insert(key, 0)) keys.push_back(key);
    });
    std::sort(keys.begin(), keys.end());
    for (int64_t key : keys) {
        int32_t* o = out_coords + 4 * count++;
        o[0] = int32_t(key >> 48), o[1] = int32_t((key >> 32) & 0xffff);
        o[2] = int32_t((key >> 16) & 0xffff), o[3] = int32_t(key & 0xffff);
    }
    return count;
}

// The voxels that rays cross, as flat indices (z * ny + y) * nx + x into a grid of shape (nz, ny, nx), the
// enumeration of occmae_core/truth.py's ray traversal: per ray, in voxel units (every voxel a unit cube), o + s u
// from its entry point p_in, the voxel p_in lies in, then for each axis a the crossings[a] integer planes it
// passes, each giving the voxel beyond it. Every operation is the PyTorch version's, in the same order and float64,
// and FMA contraction is off for this function, so both give the same voxels even where a ray meets a plane at a
// voxel's edge; the crossings are computed 64 at a time in vector code (no-trapping-math lets GCC vectorize floor,
// which changes no result). Writes rays + the sum of crossings indices to out, or, where mask is given (a grid of the same
// shape, one byte per voxel), sets each of those voxels to 1 there instead (what the local map needs, without
// the list); returns the count.
__attribute__((optimize("fp-contract=off", "no-trapping-math"))) int64_t occ_ray_cells(const double* o, const double* u,
                                                                    const double* p_in, const int64_t* crossings,
                                                                    int64_t rays, const int32_t* shape,
                                                                    int64_t* out, uint8_t* mask) {
    const int64_t nz = shape[0], ny = shape[1], nx = shape[2];
    const int64_t bound[3] = {nx, ny, nz};  // the voxel units' axes are x, y, z
    constexpr int BATCH = 64;               // crossings computed at once: the first loop below is vector code
    double flat[BATCH];
    const double top[3] = {double(nx - 1), double(ny - 1), double(nz - 1)};  // the box's last cells
    const double stride[3] = {1.0, double(nx), double(ny * nx)};
    // not std::min / std::max: GCC inlines nothing compiled with other options (fp-contract) into this function
    auto box = [](double v, double last) { return v < 0.0 ? 0.0 : v > last ? last : v; };
    int64_t n = 0;
    auto emit = [&](const int64_t* idx) {
        int64_t c[3];
        for (int b = 0; b < 3; ++b) c[b] = idx[b] < 0 ? 0 : idx[b] >= bound[b] ? bound[b] - 1 : idx[b];  // box faces
        const int64_t flat = (c[2] * ny + c[1]) * nx + c[0];
        if (mask)
            mask[flat] = 1, ++n;
        else
            out[n++] = flat;
    };
    for (int64_t r = 0; r < rays; ++r) {
        const double* ur = u + 3 * r;
        const double* pr = p_in + 3 * r;
        double first[3];
        int64_t idx[3];
        for (int b = 0; b < 3; ++b) first[b] = std::floor(pr[b]), idx[b] = int64_t(first[b]);
        emit(idx);
        for (int a = 0; a < 3; ++a) {
            const int b1 = (a + 1) % 3, b2 = (a + 2) % 3;
            const double oa = o[a], ua = ur[a], o1 = o[b1], u1 = ur[b1], o2 = o[b2], u2 = ur[b2];
            const bool forward = ua > 0;
            // plane k (0, 1, ...) is first + 1 + k forward, first - k backward: integers, exact in any order
            const double step = forward ? 1.0 : -1.0, cell = forward ? 0.0 : -1.0;
            const int64_t count = crossings[3 * r + a];
            for (int64_t k0 = 0; k0 < count; k0 += BATCH) {
                const int m = int(count - k0 < BATCH ? count - k0 : BATCH);
                const double base = (forward ? first[a] + 1 : first[a]) + step * double(k0);
                for (int j = 0; j < m; ++j) {
                    const double plane = base + step * double(j);
                    const double t = (plane - oa) / ua;
                    const double i1 = std::floor(o1 + u1 * t), i2 = std::floor(o2 + u2 * t);
                    // the voxel beyond the plane, clamped to the box (rounding at its faces); in doubles, which
                    // hold these integers exactly and keep the loop in vector code
                    flat[j] = box(plane + cell, top[a]) * stride[a] + box(i1, top[b1]) * stride[b1] +
                              box(i2, top[b2]) * stride[b2];
                }
                if (mask)
                    for (int j = 0; j < m; ++j) mask[int64_t(flat[j])] = 1;
                else
                    for (int j = 0; j < m; ++j) out[n + j] = int64_t(flat[j]);
                n += m;
            }
        }
    }
    return n;
}

// Rays from the origin o (3, voxel units) to n ends (float32 x, y, z, m, in the frame of the grid whose lower
// corner is lo (3, m) and voxel edge vs (3, m)), clipped to the grid's box and set in mask (one byte per voxel of
// shape (nz, ny, nx)) by occ_ray_cells: the clipping is occmae_core/rays.py's, operation for operation in float64
// (FMA contraction off), so that both give the same entry points and plane counts. Returns the voxels set
// (repeats counted).
__attribute__((optimize("fp-contract=off", "no-trapping-math"))) int64_t occ_ray_mask(const double* o, const float* ends,
                                                                   int64_t n, const double* lo, const double* vs,
                                                                   const int32_t* shape, uint8_t* mask) {
    constexpr int BATCH = 256;  // rays clipped at once, then traversed
    double u[3 * BATCH], p_in[3 * BATCH];
    int64_t crossings[3 * BATCH];
    const double size[3] = {double(shape[2]), double(shape[1]), double(shape[0])};
    int64_t marked = 0;
    for (int64_t r0 = 0; r0 < n; r0 += BATCH) {
        const int64_t r1 = r0 + BATCH < n ? r0 + BATCH : n;
        int m = 0;
        for (int64_t r = r0; r < r1; ++r) {
            double d[3];
            for (int a = 0; a < 3; ++a) d[a] = (double(ends[3 * r + a]) - lo[a]) / vs[a] - o[a];
            const double length = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
            if (!(length > 1e-9)) continue;
            double t_in = 0.0, t_out = length, dir[3];  // t_in: the largest entry of the slabs, at least 0
            for (int a = 0; a < 3; ++a) {
                dir[a] = d[a] / length;
                const double inv = std::fabs(dir[a]) > 1e-12 ? 1.0 / dir[a] : 1e12;
                const double t0 = (0.0 - o[a]) * inv, t1 = (size[a] - o[a]) * inv;
                const double near = t0 < t1 ? t0 : t1, far = t0 > t1 ? t0 : t1;
                t_in = near > t_in ? near : t_in;
                t_out = far < t_out ? far : t_out;
            }
            if (!(t_out > t_in)) continue;
            for (int a = 0; a < 3; ++a) {
                u[3 * m + a] = dir[a];
                p_in[3 * m + a] = o[a] + dir[a] * t_in;
                const double p_out = o[a] + dir[a] * (t_out - 1e-9);
                crossings[3 * m + a] = int64_t(std::fabs(std::floor(p_out) - std::floor(p_in[3 * m + a])));
            }
            ++m;
        }
        marked += occ_ray_cells(o, u, p_in, crossings, m, shape, nullptr, mask);
    }
    return marked;
}

// The returns of a cloud grouped by the voxel of a grid of shape (nz, ny, nx) each lies in (the local map's
// hits and ray ends): n points of `stride` floats (x, y, z first, sensor frame) moved by p' = R p + t (rt: R row
// major, then t; metres in the grid's corner frame; float64), voxel edge vs (3). slot: an int32 grid of the
// shape holding -1 everywhere, as it is again on return. Writes each group's flat voxel (z * ny + y) * nx + x to
// cells, in order of first appearance, the sum of its p' to sums (3 per group) and its size to counts; points
// outside the grid, non-finite ones and (0, 0, 0), which drivers write for no return, are left out. Returns the
// number of groups.
__attribute__((optimize("no-trapping-math"))) int64_t occ_window_cells(const float* pts, int64_t n, int64_t stride, const double* rt, const double* vs,
                         const int32_t* shape, int32_t* slot, int64_t* cells, double* sums, int64_t* counts) {
    const int64_t nz = shape[0], ny = shape[1], nx = shape[2];
    const double bound[3] = {double(nx), double(ny), double(nz)};
    const double step[3] = {1.0, double(nx), double(ny * nx)};
    constexpr int BATCH = 256;  // points moved at once: the first loop below is vector code
    double q[3][BATCH], at[BATCH];
    int64_t groups = 0;
    for (int64_t i0 = 0; i0 < n; i0 += BATCH) {
        const int m = int(n - i0 < BATCH ? n - i0 : BATCH);
        const float* base = pts + i0 * stride;
        for (int j = 0; j < m; ++j) {  // branch-free, so that it stays vector code
            const float* p = base + j * stride;
            const double x = p[0], y = p[1], z = p[2];
            const double v0 = rt[0] * x + rt[1] * y + rt[2] * z + rt[9];
            const double v1 = rt[3] * x + rt[4] * y + rt[5] * z + rt[10];
            const double v2 = rt[6] * x + rt[7] * y + rt[8] * z + rt[11];
            const double f0 = std::floor(v0 / vs[0]), f1 = std::floor(v1 / vs[1]), f2 = std::floor(v2 / vs[2]);
            const bool is_return = (x != 0.0) | (y != 0.0) | (z != 0.0);  // drivers write (0, 0, 0) for none
            const bool in_grid = (f0 >= 0) & (f0 < bound[0]) & (f1 >= 0) & (f1 < bound[1]) & (f2 >= 0) &
                                 (f2 < bound[2]);  // false for NaN
            q[0][j] = v0, q[1][j] = v1, q[2][j] = v2;
            // whole numbers below 2^53: exact in a double
            at[j] = is_return & in_grid ? f0 * step[0] + f1 * step[1] + f2 * step[2] : -1.0;
        }
        for (int j = 0; j < m; ++j) {
            if (at[j] < 0) continue;
            const int64_t flat = int64_t(at[j]);
            int32_t g = slot[flat];
            if (g < 0) {
                g = slot[flat] = int32_t(groups);
                cells[groups] = flat, counts[groups] = 0;
                sums[3 * groups] = sums[3 * groups + 1] = sums[3 * groups + 2] = 0.0;
                ++groups;
            }
            for (int a = 0; a < 3; ++a) sums[3 * g + a] += q[a][j];
            ++counts[g];
        }
    }
    for (int64_t g = 0; g < groups; ++g) slot[cells[g]] = -1;
    return groups;
}

// The local map's dense step, one pass over its n voxels: log-odds times decay, plus miss (clamped to cmin ..
// cmax) where crossed[i] (a ray of the cloud crossed the voxel), which also makes it known. The voxels the cloud
// hits or completes are set afterwards, from their values before this step.
void occ_map_decay_miss(float* lo, uint8_t* known, const uint8_t* crossed, int64_t n, float decay, float miss,
                        float cmin, float cmax) {
    for (int64_t i = 0; i < n; ++i) {  // branch-free, so that it is vector code (crossed and known hold 0 or 1)
        const float v = lo[i] * decay, missed = std::min(std::max(v + miss, cmin), cmax);
        lo[i] = crossed[i] ? missed : v;
        known[i] |= crossed[i];
    }
}

// The local map's window moved by (dx, dy, dz) voxels, in place: a grid of nz x ny x nx elements of `elem` bytes
// whose new [k, j, i] is old [k + dz, j + dy, i + dx], and zero bytes where the old window held nothing (0.0f and
// false). Rows are visited in the order that reads every source row before it is overwritten.
void occ_shift_zero(uint8_t* data, int64_t elem, int64_t nz, int64_t ny, int64_t nx, int64_t dz, int64_t dy,
                    int64_t dx) {
    const int64_t rows = nz * ny, row_bytes = nx * elem;
    const bool ahead = dz > 0 || (dz == 0 && dy > 0) || (dz == 0 && dy == 0 && dx >= 0);  // source after dest
    const int64_t keep = dx >= 0 ? nx - dx : nx + dx;  // elements of a row that stay in the window
    for (int64_t q = 0; q < rows; ++q) {
        const int64_t r = ahead ? q : rows - 1 - q;
        const int64_t k = r / ny, j = r % ny, sk = k + dz, sj = j + dy;
        uint8_t* row = data + r * row_bytes;
        if (sk < 0 || sk >= nz || sj < 0 || sj >= ny || keep <= 0) {
            std::memset(row, 0, size_t(row_bytes));
            continue;
        }
        const uint8_t* src = data + (sk * ny + sj) * row_bytes;
        if (dx >= 0) {
            std::memmove(row, src + dx * elem, size_t(keep * elem));
            std::memset(row + keep * elem, 0, size_t(dx * elem));
        } else {
            std::memmove(row - dx * elem, src, size_t(keep * elem));
            std::memset(row, 0, size_t(-dx * elem));
        }
    }
}

// The local map read for publishing, one pass over its nz slices of nxy voxels: the flat indices of the occupied
// voxels (known and log-odds >= thr), in order, into occupied (room for all), and per column of the slices where
// band[k] the highest state of its voxels into column (nxy): 0 unknown, 1 known, 2 occupied. Returns the count.
int64_t occ_map_read(const float* lo, const uint8_t* known, int64_t nz, int64_t nxy, float thr, const uint8_t* band,
                     int64_t* occupied, uint8_t* column) {
    constexpr int64_t B = 64;
    int64_t n = 0;
    for (int64_t c = 0; c < nxy; ++c) column[c] = 0;
    for (int64_t k = 0; k < nz; ++k) {
        const float* l = lo + k * nxy;
        const uint8_t* kn = known + k * nxy;
        if (band[k]) {
            for (int64_t c = 0; c < nxy; ++c) {  // vector code: known holds 0 or 1
                const uint8_t state = uint8_t(kn[c] + (kn[c] & uint8_t(l[c] >= thr)));
                column[c] = state > column[c] ? state : column[c];
            }
        }
        for (int64_t c0 = 0; c0 < nxy; c0 += B) {
            const int64_t c1 = c0 + B < nxy ? c0 + B : nxy;
            uint8_t any = 0;
            for (int64_t c = c0; c < c1; ++c) any |= kn[c] & uint8_t(l[c] >= thr);  // vector code
            if (!any) continue;  // most blocks: the map is mostly free or unknown
            for (int64_t c = c0; c < c1; ++c) {
                occupied[n] = k * nxy + c;
                n += kn[c] & uint8_t(l[c] >= thr);
            }
        }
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

#ifdef __AVX512F__
constexpr int MAX_V = 10;  // a segment: up to 10 vectors of 16 (32 registers)

struct Tap {  // one (tz, ty, j) contribution to a phase row
    const float* src;  // x[0, iz, iy, -j]: add ci * volume for channel ci
    int64_t w;         // index of w[0, co, tz, ty, tx]: add ci * w_ci
    int j;
};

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

#ifndef __AVX512F__
constexpr int MAX_ACC = 12;  // accumulator vectors of a segment: 12 of 8, the broadcasts and a load in 16 registers
constexpr int MAX_T = 3;     // x taps of one segment

// y[t][a - a0] for t in 0 .. T - 1 and a in a0 .. a0 + W V - 1: the contribution of x tap tx0 + t at input x
// position a, summed over the output row's input rows and channels, y[t][a] = sum x[row, ci, a] w[row, ci, tx0 + t].
// Each input vector is loaded once for all T taps (its T weights broadcast), from a packed row that is zero beyond
// its end, so no lane needs a mask and every load is aligned.
template <int T, int V>
void tap_segment(const float* const* rows, const float* const* w_rows, int n_rows, int c_in, int64_t pitch, int kx,
                 int a0, float* const* y) {
    vf acc[T][V];
    for (int t = 0; t < T; ++t)
        for (int v = 0; v < V; ++v) acc[t][v] = vf{};
    for (int i = 0; i < n_rows; ++i) {
        const float* s = rows[i] + a0;
        const float* wp = w_rows[i];  // [c_in][kx], from the segment's first tap
        for (int ci = 0; ci < c_in; ++ci, s += pitch, wp += kx) {
            float wv[T];
            for (int t = 0; t < T; ++t) wv[t] = wp[t];
            for (int v = 0; v < V; ++v) {
                const vf sv = vload(s + W * v);
                for (int t = 0; t < T; ++t) acc[t][v] += wv[t] * sv;
            }
        }
    }
    for (int t = 0; t < T; ++t)
        for (int v = 0; v < V; ++v) vstore(y[t] + a0 + W * v, acc[t][v]);
}

using TapSegment = void (*)(const float* const*, const float* const*, int, int, int64_t, int, int, float* const*);
template <int T, int... Vs>
void fill_segments(TapSegment* table, std::integer_sequence<int, Vs...>) {  // table[v]: v vectors, 1 .. MAX_ACC / T
    ((table[Vs + 1] = tap_segment<T, Vs + 1>), ...);
}

// occ_conv_transpose3d_f32 without AVX-512. Output rows go by (yo, zo), all output channels of one together. Per
// output channel, each x tap's sums over the input rows and channels are computed at input resolution (y[tx][a],
// tap_segment), then combined: output xo takes y[tx][a] for each tx with xo = a * sx + tx - px. The input rows
// (iz, iy) that a (zo, yo) reads are first copied, every channel of them, into a cache of rows: in x the channels
// of a row lie Z * Y * X floats apart, a multiple of 4 KiB on the usual power-of-two grids, so they all fall into
// the same cache sets and evict each other (measured on the 32 -> 8 layer: 30 ms on a 64-wide grid against 16 ms
// on a 63-wide one, one thread); the copy is 32-byte aligned and zero beyond the row's end. The cache keeps every
// iz for the last few iy, so each row of x is copied about once.
int conv_transpose3d_packed(const float* x, int c_in, int z_in, int y_in, int x_in, const float* w,
                            const float* bias, int c_out, const int32_t* kernel, const int32_t* stride,
                            const int32_t* padding, int z_out, int y_out, int x_out, int relu, float* out,
                            int threads) {
    constexpr int ROW = 4096;
    const int kz = kernel[0], ky = kernel[1], kx = kernel[2];
    const int sz = stride[0], sy = stride[1], sx = stride[2];
    const int pz = padding[0], py = padding[1], px = padding[2];
    if (x_out > ROW || x_in > ROW) return -1;
    const int64_t plane = int64_t(y_in) * x_in, volume = int64_t(z_in) * plane;
    const int64_t w_ci = int64_t(c_out) * kz * ky * kx, w_co = int64_t(kz) * ky * kx;
    const int vectors = (x_in + W - 1) / W;
    const int64_t pitch = int64_t(vectors) * W;   // a cached row: the row, zeros to the last vector's end
    const int64_t row_floats = int64_t(c_in) * pitch;  // one (iz, iy): every channel
    const int64_t y_pitch = pitch + W;            // y[tx]: zeros past `pitch`, read by the combination's shifts
    const int per_y = (ky + sy - 1) / sy + 1;     // iy rows alive at once: those of yo and of yo + 1
    const int max_rows = ((kz + sz - 1) / sz) * ((ky + sy - 1) / sy);  // (iz, iy) rows one (zo, yo) reads
    TapSegment segment[MAX_T + 1][MAX_ACC + 1] = {};
    fill_segments<1>(segment[1], std::make_integer_sequence<int, MAX_ACC / 1>{});
    fill_segments<2>(segment[2], std::make_integer_sequence<int, MAX_ACC / 2>{});
    fill_segments<3>(segment[3], std::make_integer_sequence<int, MAX_ACC / 3>{});
    // the weights as [c_out][tz][ty][c_in][tx]: what one input row and channel multiplies, adjacent
    std::vector<float> wt(size_t(c_in) * w_ci);
    for (int ci = 0; ci < c_in; ++ci)
        for (int co = 0; co < c_out; ++co)
            for (int tzy = 0; tzy < kz * ky; ++tzy)
                for (int tx = 0; tx < kx; ++tx)
                    wt[((int64_t(co) * kz * ky + tzy) * c_in + ci) * kx + tx] =
                        w[ci * w_ci + co * w_co + int64_t(tzy) * kx + tx];
    parallel_rows(int64_t(z_out) * y_out, threads, [&](int64_t begin, int64_t end) {
        // cache slot (iz, iy % per_y) holds row iy of plane iz (tag), every channel at `pitch`
        std::vector<float> storage(size_t(z_in) * per_y * row_floats + W, 0.f);
        float* cache = storage.data();
        while (reinterpret_cast<uintptr_t>(cache) % (W * sizeof(float))) ++cache;  // 32-byte aligned rows
        std::vector<int> tag(size_t(z_in) * per_y, -1);
        std::vector<float> y_storage(size_t(kx) * y_pitch + W, 0.f);
        float* y_base = y_storage.data();
        while (reinterpret_cast<uintptr_t>(y_base) % (W * sizeof(float))) ++y_base;
        std::vector<float*> ys(kx);
        for (int tx = 0; tx < kx; ++tx) ys[tx] = y_base + tx * y_pitch;
        std::vector<const float*> rows(max_rows), w_rows(max_rows);
        std::vector<int64_t> row_tzy(max_rows);
        for (int64_t g = begin; g < end; ++g) {
            const int yo = int(g / z_out), zo = int(g % z_out);
            int n_rows = 0;
            for (int tz = (zo + pz) % sz; tz < kz; tz += sz) {
                const int iz = (zo + pz - tz) / sz;
                if (iz < 0 || iz >= z_in) continue;
                for (int ty = (yo + py) % sy; ty < ky; ty += sy) {
                    const int iy = (yo + py - ty) / sy;
                    if (iy < 0 || iy >= y_in) continue;
                    const int64_t slot = int64_t(iz) * per_y + iy % per_y;
                    float* row = cache + slot * row_floats;
                    if (tag[slot] != iy) {
                        for (int ci = 0; ci < c_in; ++ci)
                            std::memcpy(row + ci * pitch, x + ci * volume + iz * plane + int64_t(iy) * x_in,
                                        size_t(x_in) * sizeof(float));
                        tag[slot] = iy;
                    }
                    rows[n_rows] = row, row_tzy[n_rows] = tz * ky + ty, ++n_rows;
                }
            }
            for (int co = 0; co < c_out; ++co) {
                const float b = bias ? bias[co] : 0.f;
                float* dst = out + ((int64_t(co) * z_out + zo) * y_out + yo) * x_out;
                if (!n_rows) {  // no input reaches this row
                    std::fill(dst, dst + x_out, relu ? std::max(b, 0.f) : b);
                    continue;
                }
                for (int tx0 = 0; tx0 < kx; tx0 += MAX_T) {
                    const int n_t = std::min(MAX_T, kx - tx0), max_v = MAX_ACC / n_t;
                    for (int i = 0; i < n_rows; ++i)
                        w_rows[i] = wt.data() + (int64_t(co) * kz * ky + row_tzy[i]) * c_in * kx + tx0;
                    for (int v0 = 0; v0 < vectors; v0 += max_v)
                        segment[n_t][std::min(max_v, vectors - v0)](rows.data(), w_rows.data(), n_rows, c_in, pitch,
                                                                    kx, v0 * W, ys.data() + tx0);
                }
                int xo = 0;
                if (kx == 3 && sx == 2 && px == 1) {
                    // the decoder's layers: xo = 2 i takes y[1][i], xo = 2 i + 1 takes y[0][i + 1] + y[2][i]; two
                    // vectors at a time, interleaved in registers
                    const vf bv = vf{} + b, zero = vf{};
                    const bool aligned = reinterpret_cast<uintptr_t>(dst) % sizeof(vf) == 0;
                    for (; xo + 2 * W <= x_out && xo / 2 + W <= pitch; xo += 2 * W) {
                        const int i = xo / 2;
                        const vf e = vload(ys[1] + i), o = vload(ys[0] + i + 1) + vload(ys[2] + i);
                        vf lo = __builtin_shuffle(e, o, vi{0, 8, 1, 9, 2, 10, 3, 11}) + bv;
                        vf hi = __builtin_shuffle(e, o, vi{4, 12, 5, 13, 6, 14, 7, 15}) + bv;
                        if (relu) lo = lo > zero ? lo : zero, hi = hi > zero ? hi : zero;
                        if (aligned) {
                            vstream(dst + xo, lo);
                            vstream(dst + xo + W, hi);
                        } else {
                            vstore(dst + xo, lo);
                            vstore(dst + xo + W, hi);
                        }
                    }
                }
                for (; xo < x_out; ++xo) {
                    float v = b;
                    for (int tx = 0; tx < kx; ++tx) {
                        const int k = xo + px - tx;
                        if (k >= 0 && k % sx == 0 && k / sx < x_in) v += ys[tx][k / sx];
                    }
                    dst[xo] = relu ? std::max(v, 0.f) : v;
                }
            }
        }
        std::atomic_thread_fence(std::memory_order_seq_cst);
    });
    return 0;
}
#endif

}  // namespace

extern "C" {

// Dense transposed 3D convolution, float32, one sample: x [C_in, Z, Y, X], w [C_in, C_out, kz, ky, kx] (PyTorch's
// ConvTranspose3d layout), out [C_out, Zo, Yo, Xo] with Zo = (Z - 1) * sz - 2 pz + kz + opz etc. (output padding
// folded into the sizes the caller passes). Multiply-adds over contiguous input rows and no scatter, in segments
// of vectors held in registers through every input row and channel of one output row (c_out, zo, yo). With
// AVX-512, per x phase r = (xo + px) % sx: the output at xo = a * sx + r - px is the sum over input channels, z
// and y taps and j of x[ci, iz, iy, a - j] * w[ci, co, tz, ty, r + sx * j], up to 10 vectors of 16 read from x with
// masked loads at the rows' ends. In the portable code, per x tap at input resolution, up to 12 vectors of 8 (up
// to 3 taps sharing each load) read from a zero-padded copy of the input rows, then combined into the output row
// (see conv_transpose3d_packed).
// Returns 0, or -1 where an output row is longer than the kernel's buffer (4096).
int occ_conv_transpose3d_f32(const float* x, int c_in, int z_in, int y_in, int x_in, const float* w, const float* bias,
                             int c_out, const int32_t* kernel, const int32_t* stride, const int32_t* padding,
                             int z_out, int y_out, int x_out, int relu, float* out, int threads) {
#ifndef __AVX512F__
    return conv_transpose3d_packed(x, c_in, z_in, y_in, x_in, w, bias, c_out, kernel, stride, padding, z_out, y_out,
                                   x_out, relu, out, threads);
#else
    constexpr int ROW = 4096;
    const int kz = kernel[0], ky = kernel[1], kx = kernel[2];
    const int sz = stride[0], sy = stride[1], sx = stride[2];
    const int pz = padding[0], py = padding[1], px = padding[2];
    const int64_t plane = int64_t(y_in) * x_in, volume = int64_t(z_in) * plane;
    const int64_t w_ci = int64_t(c_out) * kz * ky * kx, w_co = int64_t(kz) * ky * kx;
    const int phase_len = (x_out + px) / sx + 1;  // a = (xo + px) / sx runs over 0 .. phase_len - 1
    if (phase_len > ROW) return -1;
    // a phase row in segments of MAX_V vectors, the last one shorter
    const int vectors = (phase_len + 15) / 16, tail = vectors % MAX_V;
    const PhaseRow full = pick_phase_row(MAX_V, std::make_integer_sequence<int, MAX_V>{});
    const PhaseRow last = tail ? pick_phase_row(tail, std::make_integer_sequence<int, MAX_V>{}) : nullptr;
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
                int a0 = 0;
                for (int seg = 0; seg < vectors / MAX_V; ++seg, a0 += 16 * MAX_V)
                    full(taps.data(), n_taps, c_in, volume, w, w_ci, x_in, a0, acc.data() + a0);
                if (last) last(taps.data(), n_taps, c_in, volume, w, w_ci, x_in, a0, acc.data() + a0);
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
#endif
}

}  // extern "C"
