// Checks every kernel of occmae_core/model/native/sparse_conv.cpp against float64 references written here from
// the definitions (brute-force neighbour search, the sums of a convolution and of a transposed convolution as
// written, not as the kernels order them), on asymmetric grids. A program of its own, so that a build for another
// processor (aarch64 under qemu, x86-64-v3 on an AVX-512 machine) is checked where the Python tests cannot load
// it. Prints the build's instruction set, one line per failed check, and "N passed, M failed"; exits 1 on a
// failure. tests/test_native_builds.py builds and runs it.
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <map>
#include <set>
#include <tuple>
#include <vector>

extern "C" {
const char* occ_isa();
int occ_has_bf16();
int64_t occ_set_dense_cells(int64_t cells);
void occ_conv_map(const int32_t*, int64_t, const int32_t*, int64_t, const int32_t*, const int32_t*, const int32_t*,
                  const int32_t*, int32_t*, int);
int64_t occ_strided_outputs(const int32_t*, int64_t, const int32_t*, const int32_t*, const int32_t*, const int32_t*,
                            int32_t*);
int occ_conv_f32(const float*, int64_t, int, const int32_t*, int64_t, int, const float*, const float*, int, int,
                 float*, int);
void occ_shortcut_add(float*, int32_t, int32_t, int32_t, int32_t, const int32_t*, int64_t, const float*);
int occ_conv_transpose3d_f32(const float*, int, int, int, int, const float*, const float*, int, const int32_t*,
                             const int32_t*, const int32_t*, int, int, int, int, float*, int);
}

namespace {

int passed = 0, failed = 0;

void expect(bool ok, const char* what, double value = 0) {
    if (ok) {
        ++passed;
    } else {
        ++failed;
        std::printf("FAILED %s (%g)\n", what, value);
    }
}

uint64_t state = 88172645463325252ull;
uint64_t next() {  // xorshift64: the same numbers on every processor
    state ^= state << 13, state ^= state >> 7, state ^= state << 17;
    return state;
}
float uniform() { return float(next() % 2000001) / 1e6f - 1.f; }  // -1 .. 1

using Voxel = std::tuple<int32_t, int32_t, int32_t, int32_t>;

// n distinct voxels (b, z, y, x) on a grid of `shape`, two batches, in random order
std::vector<int32_t> voxels(int n, const int32_t* shape) {
    std::set<Voxel> seen;
    std::vector<int32_t> c;
    while (int(seen.size()) < n) {
        Voxel v{int32_t(next() % 2), int32_t(next() % shape[0]), int32_t(next() % shape[1]),
                int32_t(next() % shape[2])};
        if (seen.insert(v).second)
            c.insert(c.end(), {std::get<0>(v), std::get<1>(v), std::get<2>(v), std::get<3>(v)});
    }
    return c;
}

void check_maps_and_convolution(bool dense) {
    const int32_t shape[3] = {5, 7, 11}, kernel[3] = {3, 3, 3};
    const int m = 150, k = 27;
    std::vector<int32_t> in = voxels(m, shape);
    std::map<Voxel, int32_t> row_of;
    for (int i = 0; i < m; ++i) row_of[{in[4 * i], in[4 * i + 1], in[4 * i + 2], in[4 * i + 3]}] = i;
    // strided outputs, stride (2, 1, 2), padding (1, 1, 0): every output some tap reaches, sorted
    const int32_t stride[3] = {2, 1, 2}, padding[3] = {1, 1, 0};
    int32_t out_shape[3];
    for (int a = 0; a < 3; ++a) out_shape[a] = (shape[a] + 2 * padding[a] - kernel[a]) / stride[a] + 1;
    std::set<Voxel> want;
    for (int i = 0; i < m; ++i)
        for (int zo = 0; zo < out_shape[0]; ++zo)
            for (int yo = 0; yo < out_shape[1]; ++yo)
                for (int xo = 0; xo < out_shape[2]; ++xo) {
                    const int dz = in[4 * i + 1] - (zo * stride[0] - padding[0]);
                    const int dy = in[4 * i + 2] - (yo * stride[1] - padding[1]);
                    const int dx = in[4 * i + 3] - (xo * stride[2] - padding[2]);
                    if (dz >= 0 && dz < 3 && dy >= 0 && dy < 3 && dx >= 0 && dx < 3) want.insert({in[4 * i], zo, yo, xo});
                }
    std::vector<int32_t> outs(4 * m * k);
    const int64_t n_out = occ_strided_outputs(in.data(), m, out_shape, kernel, stride, padding, outs.data());
    std::vector<int32_t> expected;
    for (const Voxel& v : want) expected.insert(expected.end(), {std::get<0>(v), std::get<1>(v), std::get<2>(v), std::get<3>(v)});
    outs.resize(4 * n_out);
    expect(outs == expected, "strided outputs: every reached voxel once, sorted", double(n_out));
    // maps: submanifold (own coordinates, stride 1, padding 1) and strided, against a brute-force search
    const int32_t one[3] = {1, 1, 1};
    struct Case { const std::vector<int32_t>* out; const int32_t* stride; const int32_t* padding; const char* name; };
    for (const Case& c : {Case{&in, one, one, "submanifold map"}, Case{&outs, stride, padding, "strided map"}}) {
        const int64_t mo = int64_t(c.out->size() / 4);
        std::vector<int32_t> nbr(mo * k);
        occ_conv_map(in.data(), m, c.out->data(), mo, shape, kernel, c.stride, c.padding, nbr.data(), 2);
        int wrong = 0;
        for (int64_t o = 0; o < mo; ++o)
            for (int t = 0; t < k; ++t) {
                const int32_t* q = c.out->data() + 4 * o;
                Voxel v{q[0], q[1] * c.stride[0] - c.padding[0] + t / 9, q[2] * c.stride[1] - c.padding[1] + t / 3 % 3,
                        q[3] * c.stride[2] - c.padding[2] + t % 3};
                auto hit = row_of.find(v);
                wrong += nbr[o * k + t] != (hit == row_of.end() ? m : hit->second);
            }
        expect(wrong == 0, c.name, wrong);
        // convolution over that map against float64 sums, for each channel count the kernels have
        for (int c_out : {16, 32, 64, 128}) {
            const int c_in = c_out == 16 ? 3 : c_out / 2 + 1;
            std::vector<float> x(m * c_in), w(k * c_in * c_out), bias(c_out), got(mo * c_out);
            for (float& v : x) v = uniform();
            for (float& v : w) v = uniform();
            for (float& v : bias) v = uniform();
            for (int relu = 0; relu < 2; ++relu) {
                expect(occ_conv_f32(x.data(), m, c_in, nbr.data(), mo, k, w.data(), bias.data(), c_out, relu,
                                    got.data(), 2) == 0, "convolution runs");
                double err = 0, top = 0;
                for (int64_t o = 0; o < mo; ++o)
                    for (int co = 0; co < c_out; ++co) {
                        double sum = bias[co];
                        for (int t = 0; t < k; ++t) {
                            const int32_t j = nbr[o * k + t];
                            if (j == m) continue;
                            for (int ci = 0; ci < c_in; ++ci) sum += double(x[j * c_in + ci]) * w[(t * c_in + ci) * c_out + co];
                        }
                        if (relu && sum < 0) sum = 0;
                        err = std::fmax(err, std::fabs(got[o * c_out + co] - sum));
                        top = std::fmax(top, std::fabs(sum));
                    }
                expect(err <= 1e-5 * top, dense ? "convolution (dense table) within 1e-5" : "convolution (hash) within 1e-5",
                       err / top);
            }
        }
    }
}

void check_transposed(int c_in, int c_out, int zi, int yi, int xi, const int32_t* kernel, const int32_t* stride,
                      const int32_t* padding, const int32_t* output_padding) {
    const int kz = kernel[0], ky = kernel[1], kx = kernel[2], taps = kz * ky * kx;
    const int zo = (zi - 1) * stride[0] - 2 * padding[0] + kz + output_padding[0];
    const int yo = (yi - 1) * stride[1] - 2 * padding[1] + ky + output_padding[1];
    const int xo = (xi - 1) * stride[2] - 2 * padding[2] + kx + output_padding[2];
    std::vector<float> x(int64_t(c_in) * zi * yi * xi), w(c_in * c_out * taps), bias(c_out);
    for (float& v : x) v = uniform();
    for (float& v : w) v = uniform();
    for (float& v : bias) v = uniform();
    // float64 reference: each input voxel scattered through each tap, as the transposed convolution is defined
    std::vector<double> want(int64_t(c_out) * zo * yo * xo);
    for (int co = 0; co < c_out; ++co)
        for (int64_t i = 0; i < int64_t(zo) * yo * xo; ++i) want[co * int64_t(zo) * yo * xo + i] = bias[co];
    for (int ci = 0; ci < c_in; ++ci)
        for (int z = 0; z < zi; ++z)
            for (int y = 0; y < yi; ++y)
                for (int xx = 0; xx < xi; ++xx)
                    for (int t = 0; t < taps; ++t) {
                        const int oz = z * stride[0] - padding[0] + t / (ky * kx);
                        const int oy = y * stride[1] - padding[1] + t / kx % ky;
                        const int ox = xx * stride[2] - padding[2] + t % kx;
                        if (oz < 0 || oz >= zo || oy < 0 || oy >= yo || ox < 0 || ox >= xo) continue;
                        const double v = x[((int64_t(ci) * zi + z) * yi + y) * xi + xx];
                        for (int co = 0; co < c_out; ++co)
                            want[((int64_t(co) * zo + oz) * yo + oy) * xo + ox] += v * w[(ci * c_out + co) * taps + t];
                    }
    for (int relu = 0; relu < 2; ++relu) {
        std::vector<float> got(want.size());
        expect(occ_conv_transpose3d_f32(x.data(), c_in, zi, yi, xi, w.data(), bias.data(), c_out, kernel, stride,
                                        padding, zo, yo, xo, relu, got.data(), 2) == 0, "transposed convolution runs");
        double err = 0, top = 0;
        for (size_t i = 0; i < want.size(); ++i) {
            const double v = relu && want[i] < 0 ? 0 : want[i];
            err = std::fmax(err, std::fabs(got[i] - v));
            top = std::fmax(top, std::fabs(v));
        }
        expect(err <= 1e-5 * top, "transposed convolution within 1e-5", err / top);
    }
}

void check_shortcut() {
    const int32_t nz = 4, ny = 5, nx = 6, height = 3;
    const int32_t coords[] = {0, 0, 0, 0, 0, 2, 4, 5, 1, 1, 2, 3, 1, 3, 0, 5};
    std::vector<float> values(4 * 27), logits(2 * nz * ny * nx, 0.5f);
    for (float& v : values) v = uniform();
    std::vector<double> want(logits.begin(), logits.end());
    for (int i = 0; i < 4; ++i)
        for (int t = 0; t < 27; ++t) {
            const int z = coords[4 * i + 1] - (t / 9 - 1), y = coords[4 * i + 2] - (t / 3 % 3 - 1);
            const int x = coords[4 * i + 3] - (t % 3 - 1);
            if (z >= 0 && z < height && y >= 0 && y < ny && x >= 0 && x < nx)
                want[((coords[4 * i] * nz + z) * ny + y) * nx + x] += values[i * 27 + t];
        }
    occ_shortcut_add(logits.data(), nz, ny, nx, height, coords, 4, values.data());
    double err = 0;
    for (size_t i = 0; i < want.size(); ++i) err = std::fmax(err, std::fabs(logits[i] - want[i]));
    expect(err <= 1e-6, "shortcut scatter-add", err);
}

}  // namespace

int main() {
    std::printf("isa %s, bfloat16 %d\n", occ_isa(), occ_has_bf16());
    check_maps_and_convolution(true);
    const int64_t was = occ_set_dense_cells(0);  // the hash lookups of grids beyond the dense table's limit
    check_maps_and_convolution(false);
    occ_set_dense_cells(was);
    const int32_t s1[3] = {4, 2, 2}, s2[3] = {3, 2, 2}, s3[3] = {1, 3, 2}, s4[3] = {1, 1, 2}, s5[3] = {2, 1, 3};
    const int32_t p1[3] = {1, 1, 1}, p3[3] = {0, 2, 1}, p5[3] = {1, 2, 2};
    const int32_t op1[3] = {1, 1, 1}, op3[3] = {0, 2, 1}, op4[3] = {0, 0, 1}, op5[3] = {1, 0, 2};
    const int32_t k3[3] = {3, 3, 3}, k5[3] = {2, 4, 5};
    check_transposed(32, 8, 3, 5, 19, k3, s1, p1, op1);  // the dense decoder's 32 -> 8 layer, on a small grid
    check_transposed(8, 1, 4, 6, 37, k3, s2, p1, op1);   // its output layer
    check_transposed(2, 2, 4, 3, 5, k3, s3, p3, op3);    // stride 1 in z, a padding beyond what x reaches
    check_transposed(3, 1, 2, 3, 170, k3, s4, p1, op4);  // rows of 340: several register segments
    check_transposed(4, 2, 3, 4, 29, k5, s5, p5, op5);   // 5 x taps: a segment of 3 taps, then one of 2
    check_shortcut();
    std::printf("%d passed, %d failed\n", passed, failed);
    return failed ? 1 : 0;
}
