// Winograd F(4x4, 3x3) convolution for XLA:CPU through the XLA FFI (hpe_jax.nn.winograd).
//
// A stride-1, padding-1 3x3 convolution, NHWC float32, run a block of 4x4 output tiles at a time:
// the input transform (B^T d B), 36 matmuls against the transformed kernel (G g G^T, packed by the
// caller), the output transform (A^T m A), with each block's tiles kept in cache. 36 multiplies per
// 4x4 tile instead of 144 (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016;
// points 0, +-1, +-2). The channel counts must be multiples of 8 (input) and 16 (output); the caller
// checks. Needs AVX2 + FMA; the caller checks that too.
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kTile = 4;   // output tile side
constexpr int kAlpha = 6;  // input tile side
constexpr int kPlanes = kAlpha * kAlpha;

// Runs body(begin, end) over [0, n) in chunks on the caller and the pool's threads. The caller claims
// chunks too, so it only ever waits for chunks a running thread has claimed.
template <typename F>
void ParallelFor(ffi::ThreadPool& pool, int64_t n, const F& body) {
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  if (threads == 1 || n < 2) {
    body(0, n);
    return;
  }
  const int64_t chunks = n;
  struct State {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto state = std::make_shared<State>();
  auto run = [state, chunks, &body] {
    for (int64_t i; (i = state->next.fetch_add(1)) < chunks;) {
      body(i, i + 1);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < threads; ++t) pool.Schedule(decltype(run)(run));
  run();
  while (state->done.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
}

// B^T d for one column of six vectors.
inline void InputColumn(const __m256 d[6], __m256 r[6]) {
  const __m256 four = _mm256_set1_ps(4.f), five = _mm256_set1_ps(5.f), two = _mm256_set1_ps(2.f);
  r[0] = _mm256_add_ps(_mm256_fnmadd_ps(five, d[2], _mm256_mul_ps(four, d[0])), d[4]);
  r[1] = _mm256_fnmadd_ps(four, _mm256_add_ps(d[1], d[2]), _mm256_add_ps(d[3], d[4]));
  r[2] = _mm256_fmadd_ps(four, _mm256_sub_ps(d[1], d[2]), _mm256_sub_ps(d[4], d[3]));
  r[3] = _mm256_fmadd_ps(two, _mm256_sub_ps(d[3], d[1]), _mm256_sub_ps(d[4], d[2]));
  r[4] = _mm256_fmadd_ps(two, _mm256_sub_ps(d[1], d[3]), _mm256_sub_ps(d[4], d[2]));
  r[5] = _mm256_add_ps(_mm256_fnmadd_ps(five, d[3], _mm256_mul_ps(four, d[1])), d[5]);
}

// A^T m for one column of six vectors.
inline void OutputColumn(const __m256 m[6], __m256 o[4]) {
  const __m256 two = _mm256_set1_ps(2.f), four = _mm256_set1_ps(4.f), eight = _mm256_set1_ps(8.f);
  const __m256 s12 = _mm256_add_ps(m[1], m[2]), d12 = _mm256_sub_ps(m[1], m[2]);
  const __m256 s34 = _mm256_add_ps(m[3], m[4]), d34 = _mm256_sub_ps(m[3], m[4]);
  o[0] = _mm256_add_ps(_mm256_add_ps(m[0], s12), s34);
  o[1] = _mm256_fmadd_ps(two, d34, d12);
  o[2] = _mm256_fmadd_ps(four, s34, s12);
  o[3] = _mm256_add_ps(_mm256_fmadd_ps(eight, d34, d12), m[5]);
}

struct Shape {
  int64_t n, h, w, c, k, th, tw;
  int64_t tiles() const { return n * th * tw; }
};

// Input transform of tiles [t0, t0 + nt) into u[36][rows][c] (row r: tile t0 + r).
void InputTiles(const float* x, const Shape& s, int64_t t0, int64_t nt, int64_t rows, float* u) {
  alignas(32) float zeros[8] = {};
  for (int64_t r = 0; r < nt; ++r) {
    const int64_t tile = t0 + r, b = tile / (s.th * s.tw), ty = tile / s.tw % s.th, tx = tile % s.tw;
    const float* src[kAlpha][kAlpha];
    for (int i = 0; i < kAlpha; ++i) {
      const int64_t row = ty * kTile + i - 1;
      for (int j = 0; j < kAlpha; ++j) {
        const int64_t col = tx * kTile + j - 1;
        const bool inside = row >= 0 && row < s.h && col >= 0 && col < s.w;
        src[i][j] = inside ? x + ((b * s.h + row) * s.w + col) * s.c : nullptr;
      }
    }
    for (int64_t c0 = 0; c0 < s.c; c0 += 8) {
      __m256 t[kAlpha][kAlpha];  // t[i][j] = (B^T d)[i][j]
      for (int j = 0; j < kAlpha; ++j) {
        __m256 d[kAlpha], col[kAlpha];
        for (int i = 0; i < kAlpha; ++i) d[i] = _mm256_loadu_ps(src[i][j] ? src[i][j] + c0 : zeros);
        InputColumn(d, col);
        for (int i = 0; i < kAlpha; ++i) t[i][j] = col[i];
      }
      for (int i = 0; i < kAlpha; ++i) {
        __m256 v[kAlpha];
        InputColumn(t[i], v);
        for (int j = 0; j < kAlpha; ++j) _mm256_store_ps(u + ((i * kAlpha + j) * rows + r) * s.c + c0, v[j]);
      }
    }
  }
}

// Output transform of m[36][rows][k] for tiles [t0, t0 + nt) into y, cropped to h x w.
void OutputTiles(const float* m, const Shape& s, int64_t t0, int64_t nt, int64_t rows, float* y) {
  for (int64_t r = 0; r < nt; ++r) {
    const int64_t tile = t0 + r, b = tile / (s.th * s.tw), ty = tile / s.tw % s.th, tx = tile % s.tw;
    const int64_t prows = std::min<int64_t>(kTile, s.h - ty * kTile), pcols = std::min<int64_t>(kTile, s.w - tx * kTile);
    for (int64_t k0 = 0; k0 < s.k; k0 += 8) {
      __m256 t[kTile][kAlpha];  // t = A^T m
      for (int j = 0; j < kAlpha; ++j) {
        __m256 v[kAlpha], o[kTile];
        for (int i = 0; i < kAlpha; ++i) v[i] = _mm256_load_ps(m + ((i * kAlpha + j) * rows + r) * s.k + k0);
        OutputColumn(v, o);
        for (int p = 0; p < kTile; ++p) t[p][j] = o[p];
      }
      for (int p = 0; p < prows; ++p) {
        __m256 o[kTile];
        OutputColumn(t[p], o);
        float* dst = y + ((b * s.h + ty * kTile + p) * s.w + tx * kTile) * s.k + k0;
        for (int q = 0; q < pcols; ++q) _mm256_storeu_ps(dst + q * s.k, o[q]);
      }
    }
  }
}

// c[6 x 16] = a[6 x kc] b[kc x 16]: a's rows lda apart, b packed 16 wide, c's rows ldc apart.
inline void Gemm6x16(int64_t kc, const float* a, int64_t lda, const float* b, float* c, int64_t ldc) {
  __m256 c00 = _mm256_setzero_ps(), c01 = c00, c10 = c00, c11 = c00, c20 = c00, c21 = c00, c30 = c00,
         c31 = c00, c40 = c00, c41 = c00, c50 = c00, c51 = c00;
  for (int64_t k = 0; k < kc; ++k) {
    const __m256 b0 = _mm256_load_ps(b + 16 * k), b1 = _mm256_load_ps(b + 16 * k + 8);
    __m256 av = _mm256_broadcast_ss(a + k);
    c00 = _mm256_fmadd_ps(av, b0, c00);
    c01 = _mm256_fmadd_ps(av, b1, c01);
    av = _mm256_broadcast_ss(a + lda + k);
    c10 = _mm256_fmadd_ps(av, b0, c10);
    c11 = _mm256_fmadd_ps(av, b1, c11);
    av = _mm256_broadcast_ss(a + 2 * lda + k);
    c20 = _mm256_fmadd_ps(av, b0, c20);
    c21 = _mm256_fmadd_ps(av, b1, c21);
    av = _mm256_broadcast_ss(a + 3 * lda + k);
    c30 = _mm256_fmadd_ps(av, b0, c30);
    c31 = _mm256_fmadd_ps(av, b1, c31);
    av = _mm256_broadcast_ss(a + 4 * lda + k);
    c40 = _mm256_fmadd_ps(av, b0, c40);
    c41 = _mm256_fmadd_ps(av, b1, c41);
    av = _mm256_broadcast_ss(a + 5 * lda + k);
    c50 = _mm256_fmadd_ps(av, b0, c50);
    c51 = _mm256_fmadd_ps(av, b1, c51);
  }
  _mm256_store_ps(c, c00);
  _mm256_store_ps(c + 8, c01);
  _mm256_store_ps(c + ldc, c10);
  _mm256_store_ps(c + ldc + 8, c11);
  _mm256_store_ps(c + 2 * ldc, c20);
  _mm256_store_ps(c + 2 * ldc + 8, c21);
  _mm256_store_ps(c + 3 * ldc, c30);
  _mm256_store_ps(c + 3 * ldc + 8, c31);
  _mm256_store_ps(c + 4 * ldc, c40);
  _mm256_store_ps(c + 4 * ldc + 8, c41);
  _mm256_store_ps(c + 5 * ldc, c50);
  _mm256_store_ps(c + 5 * ldc + 8, c51);
}

float* Aligned64(std::vector<float>& store, size_t size) {
  if (store.size() < size + 16) store.resize(size + 16);
  return reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(store.data()) + 63) & ~uintptr_t(63));
}

void Convolve(ffi::ThreadPool& pool, const float* x, const float* wt, float* y, const Shape& s) {
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  // Tiles a block: a transformed block (36 x rows x channels) of ~2 MiB at most, and at least four
  // blocks a thread so that the last ones balance.
  const int64_t by_cache = std::max<int64_t>(6, std::min<int64_t>(96, 16384 / std::max(s.c, s.k) / 6 * 6));
  const int64_t by_threads = std::max<int64_t>(6, (s.tiles() + 4 * threads - 1) / (4 * threads) + 5) / 6 * 6;
  const int64_t rows = std::min(by_cache, by_threads);
  const int64_t blocks = (s.tiles() + rows - 1) / rows;
  ParallelFor(pool, blocks, [&](int64_t begin, int64_t end) {
    // Per-thread scratch kept between calls: a fresh allocation a call would fault its pages in again.
    thread_local std::vector<float> u_store, m_store;
    float* u = Aligned64(u_store, size_t(kPlanes) * rows * s.c);
    float* m = Aligned64(m_store, size_t(kPlanes) * rows * s.k);
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t t0 = blk * rows, nt = std::min(rows, s.tiles() - t0);
      const int64_t used = (nt + 5) / 6 * 6;  // the matmul runs six rows at a time
      InputTiles(x, s, t0, nt, rows, u);
      for (int p = 0; p < kPlanes; ++p) std::fill(u + (p * rows + nt) * s.c, u + (p * rows + used) * s.c, 0.f);
      for (int p = 0; p < kPlanes; ++p)
        for (int64_t kb = 0; kb < s.k / 16; ++kb) {
          const float* b = wt + (p * (s.k / 16) + kb) * s.c * 16;
          for (int64_t r0 = 0; r0 < used; r0 += 6)
            Gemm6x16(s.c, u + (p * rows + r0) * s.c, s.c, b, m + (p * rows + r0) * s.k + kb * 16, s.k);
        }
      OutputTiles(m, s, t0, nt, rows, y);
    }
  });
}

ffi::Error ConvImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32, 4> x, ffi::Buffer<ffi::F32, 4> wt,
                    ffi::ResultBuffer<ffi::F32, 4> y) {
  const auto xd = x.dimensions(), wd = wt.dimensions(), yd = y->dimensions();
  Shape s{xd[0], xd[1], xd[2], xd[3], yd[3], (xd[1] + kTile - 1) / kTile, (xd[2] + kTile - 1) / kTile};
  if (s.c % 8 || s.k % 16 || wd[0] != kPlanes || wd[1] * 16 != s.k || wd[2] != s.c || wd[3] != 16 ||
      yd[0] != s.n || yd[1] != s.h || yd[2] != s.w)
    return ffi::Error::InvalidArgument("winograd: kernel, input and output shapes do not match");
  Convolve(pool, x.typed_data(), wt.typed_data(), y->typed_data(), s);
  return ffi::Error::Success();
}

}  // namespace

using F32R4 = ffi::Buffer<ffi::F32, 4>;
XLA_FFI_DEFINE_HANDLER_SYMBOL(HpeWinogradConv3x3, ConvImpl,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<F32R4>().Arg<F32R4>().Ret<F32R4>());
