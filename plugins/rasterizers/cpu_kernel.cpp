// cpu_kernel rasterizer: EWA projection, tile binning and alpha compositing of 3D Gaussians on the
// CPU, forward and backward, with the exact rules of the torch reference (see
// omnimap_core/interfaces/rasterizer.py and omnimap_core/gaussians/projection.py); colours and
// opacities come from torch. Plain C++ with an extern "C" interface called through ctypes: without torch headers
// it compiles in about a second instead of most of a minute.
//
// Parallelism: OpenMP over tiles (binning: over Gaussians; projection: over Gaussians, vectorised
// across them). Inside a tile the innermost loop runs over one row of the tile's pixels for one
// Gaussian at a time, so that it vectorises; every per-pixel decision is a select, not a branch.
//
// Forward and backward must take the same per-pixel decisions (does Gaussian k count here?), so
// both evaluate alpha through the same inline functions, and the file is built without
// -ffast-math and with -ffp-contract=off (see cpu_kernel.py): the compiler may then neither
// reassociate nor fuse differently in the two loops. exp() and the projection's log() come from our
// own vectorisable polynomials, since glibc's vector expf / logf are only used under -ffast-math;
// exp()'s polynomial fuses its multiply-adds explicitly where the build targets FMA (-march; the
// same in every loop).

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <vector>

namespace {

constexpr float kAlphaThreshold = 1.0f / 255.0f;
constexpr float kTransmittanceStop = 1e-4f;
constexpr float kMaxAlpha = 0.99f;
// per-Gaussian gradient channels: means2d (2), conics (3), opacity, colour (3), depth
constexpr int kChannels = 10;

// a * b + c, fused where the build targets FMA (one instruction, one rounding), else two operations
inline float madd(float a, float b, float c) {
#ifdef __FMA__
  return std::fma(a, b, c);
#else
  return a * b + c;
#endif
}

// e^x to ~1 ulp (Cephes expf). x is clamped to [-87, 88]: e^-87 ~ 1.6e-38 is far below any alpha
// that counts, and a NaN input also becomes e^-87 (a NaN power never counts in the reference).
inline float exp_approx(float x) {
  x = x > -87.0f ? x : -87.0f;
  x = x < 88.0f ? x : 88.0f;
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = madd(p, r, 1.3981999507e-3f);
  p = madd(p, r, 8.3334519073e-3f);
  p = madd(p, r, 4.1665795894e-2f);
  p = madd(p, r, 1.6666665459e-1f);
  p = madd(p, r, 5.0000001201e-1f);
  p = madd(p * r, r, r) + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

// ln(x) for x >= 1 to ~1 ulp (Cephes logf), vectorisable as exp_approx is.
inline float log_approx(float x) {
  int32_t bits;
  std::memcpy(&bits, &x, sizeof bits);
  float e = static_cast<float>(((bits >> 23) & 0xFF) - 126);
  bits = (bits & 0x807FFFFF) | 0x3F000000;  // the mantissa, in [0.5, 1)
  float m;
  std::memcpy(&m, &bits, sizeof m);
  const bool low = m < 0.707106781186547524f;
  e = low ? e - 1.0f : e;
  m = low ? m + m - 1.0f : m - 1.0f;
  const float z = m * m;
  float y = 7.0376836292e-2f;
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  y += -2.12194440e-4f * e;
  y += -0.5f * z;
  return m + y + 0.693359375f * e;
}

// the exponent of the Gaussian at offset (dx, dy) from its centre, as the reference computes it
inline float gauss_power(float ca, float cb, float cc, float dx, float dy) {
  return -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
}

struct Scene {
  const float* means2d;    // [N, 2]
  const float* conics;     // [N, 3]
  const float* opacities;  // [N]
  const float* colors;     // [N, 3]
  const float* depths;     // [N]
  const int32_t* boxes;    // [N, 4] pixel box x0, x1, y0, y1 (inclusive) of each kept Gaussian
  const int64_t* offsets;  // [tiles + 1] start of each tile's list in ids
  const int32_t* ids;      // [M] Gaussian indices, each tile's list front to back
  int width, height, tile_size, tiles_x, tiles_y;
};

// The tile of a pixel coordinate: a shift for a power-of-two tile size (an integer division by a
// run-time value costs tens of cycles, and binning does four per Gaussian).
struct TileOf {
  int size, shift;
  explicit TileOf(int tile_size) : size(tile_size), shift(-1) {
    if ((tile_size & (tile_size - 1)) == 0)
      for (shift = 0; (1 << shift) < tile_size; ++shift) {
      }
  }
  int operator()(int pixel) const { return shift >= 0 ? pixel >> shift : pixel / size; }
};

// Key whose unsigned order is the float order (negative depths included).
inline uint32_t sortable(float value) {
  uint32_t bits;
  std::memcpy(&bits, &value, sizeof bits);
  return (bits & 0x80000000u) ? ~bits : bits | 0x80000000u;
}

// Stable LSD radix sort of ``order`` by ``keys``: equal depths keep ascending Gaussian index.
// Three passes of 11, 11 and 10 bits; a pass whose digit all keys share is skipped.
void radix_sort(std::vector<uint32_t>& keys, std::vector<int32_t>& order) {
  const size_t n = keys.size();
  std::vector<uint32_t> keys_tmp(n);
  std::vector<int32_t> order_tmp(n);
  constexpr int kBits = 11, kBuckets = 1 << kBits;
  for (int shift = 0; shift < 32; shift += kBits) {
    std::vector<size_t> count(kBuckets + 1, 0);
    for (size_t i = 0; i < n; ++i) ++count[((keys[i] >> shift) & (kBuckets - 1)) + 1];
    if (n == 0 || std::find(count.begin(), count.end(), n) != count.end()) continue;  // one digit throughout
    for (int b = 0; b < kBuckets; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(keys[i] >> shift) & (kBuckets - 1)]++;
      keys_tmp[dst] = keys[i];
      order_tmp[dst] = order[i];
    }
    keys.swap(keys_tmp);
    order.swap(order_tmp);
  }
}

// The compositing loops' per-Gaussian constants.
struct Splat {
  float mx, my, ca, cb, cc, o, z, red, green, blue;
  int32_t id, position;
};

inline Splat load_splat(const Scene& s, int32_t g, int32_t position) {
  return {s.means2d[2 * g], s.means2d[2 * g + 1], s.conics[3 * g], s.conics[3 * g + 1], s.conics[3 * g + 2],
          s.opacities[g], s.depths[g], s.colors[3 * g], s.colors[3 * g + 1], s.colors[3 * g + 2], g, position};
}

// A Gaussian's pixel box clipped to the tile: rows and columns relative to the tile's corner.
struct Span {
  int row0, row1, col0, col1;
};

inline Span tile_span(const Scene& s, int32_t g, int u0, int v0, int ts) {
  const int32_t* box = s.boxes + 4 * g;
  return {std::max(box[2], v0) - v0, std::min(box[3], v0 + ts - 1) - v0,
          std::max(box[0], u0) - u0, std::min(box[1], u0 + ts - 1) - u0};
}

// 16-pixel tile rows are composited in halves of 8, each half a Gaussian's columns touch in
// turn: the pixels outside its box are ones where it cannot count (alpha < 1/255), as the rows
// outside it are, so leaving them out changes nothing; it halves the work for the small Gaussians
// most tiles are made of, a half whose pixels are all done is skipped on its own, and one 8-lane
// row at a time keeps the loops' state in fewer registers than a 16-lane one (AVX2: two vectors).
// Forward and backward pick the same lanes for the same Gaussian.
constexpr int kHalf = 8;

// The halves [first, last] of a 16-wide row that a span's columns touch.
inline int first_half_of(const Span& span) { return span.col0 < kHalf ? 0 : 1; }
inline int last_half_of(const Span& span) { return span.col1 < kHalf ? 0 : 1; }

// Forward per-pixel state of one tile, row-major with stride ts.
struct ForwardTile {
  float *T, *done, *R, *G, *B, *D, *best_w;
  int32_t *best, *last;
};

// Composites Gaussian ``s`` into lanes [lo, lo + W) (W = 0: all ``ts``) of the tile rows whose
// ``live`` flag is set among [row0, row1]; tracks each pixel's largest weight if kBest.
template <int W, bool kBest>
inline void forward_rows(const Splat& s, const ForwardTile& t, int ts, int lo, int row0, int row1, int u0, int v0,
                         const uint8_t* live) {
  const int lanes = W > 0 ? W : ts;
  for (int row = row0; row <= row1; ++row) {
    if (!live[row]) continue;  // every pixel of the row has stopped
    const float dy = static_cast<float>(v0 + row) - s.my;
    const int at = row * ts + lo;
    float* __restrict Tr = t.T + at;
    float* __restrict doner = t.done + at;
    float* __restrict Rr = t.R + at;
    float* __restrict Gr = t.G + at;
    float* __restrict Br = t.B + at;
    float* __restrict Dr = t.D + at;
    float* __restrict bwr = t.best_w + at;
    int32_t* __restrict bestr = t.best + at;
    int32_t* __restrict lastr = t.last + at;
#pragma omp simd
    for (int col = 0; col < lanes; ++col) {
      const float dx = static_cast<float>(u0 + lo + col) - s.mx;
      const float power = gauss_power(s.ca, s.cb, s.cc, dx, dy);
      const float oG = s.o * exp_approx(power);
      const float alpha = oG > kMaxAlpha ? kMaxAlpha : oG;
      // masks as 0/1 floats, and alpha >= 1/255 tested as oG >= 1/255 (the same, as
      // 0.99 > 1/255): GCC 12 does not vectorise this loop with bool selects mixed in
      const float counted = (doner[col] == 0.0f) & (power <= 0.0f) & (oG >= kAlphaThreshold) ? 1.0f : 0.0f;
      const float T_here = Tr[col];
      const float test_T = T_here * (1.0f - alpha);
      // the first Gaussian that would take T below the stop ends the pixel, uncomposited
      const float stop = test_T < kTransmittanceStop ? counted : 0.0f;
      const float contributes = counted - stop;
      const float w = contributes * (alpha * T_here);
      Rr[col] += w * s.red;
      Gr[col] += w * s.green;
      Br[col] += w * s.blue;
      Dr[col] += w * s.z;
      if constexpr (kBest) {
        const float best_here = bwr[col];
        const bool better = w > best_here;  // strict: ties go to the nearer Gaussian
        // = better ? w : best_here (w, best_here >= +0); the + 0 makes it a new value, which GCC
        // stores as it is rather than as a masked store of w (slow on AMD)
        bwr[col] = std::max(best_here, w) + 0.0f;
        bestr[col] = better ? s.id : bestr[col];
      }
      // arithmetic, not a select: GCC turns the select into a masked store, slow on AMD; the
      // same value for a finite alpha (contributes is 0 or 1)
      Tr[col] = T_here * (1.0f - contributes * alpha);
      doner[col] += stop;
      lastr[col] = contributes != 0.0f ? s.position : lastr[col];
    }
  }
}

template <int TS, bool kBest>
void forward_tiles(const Scene& s, int threads, const float* background, float* rgb, float* depth_out,
                   float* T_out, int32_t* best_out, int32_t* last_out) {
  const int n_tiles = s.tiles_x * s.tiles_y;
#pragma omp parallel num_threads(threads)
  {
    const int ts = TS > 0 ? TS : s.tile_size;
    const int P = ts * ts;
    std::vector<float> T(P), done(P), R(P), G(P), B(P), D(P), best_w(P);
    std::vector<int32_t> best(P), last(P);
    const ForwardTile t{T.data(), done.data(), R.data(), G.data(), B.data(), D.data(), best_w.data(),
                        best.data(), last.data()};
    // some pixel of the row's left half (live_half[0][row]), right half (live_half[1][row]) or
    // anywhere in it (live_row[row]) is still compositing; refreshed every 32 Gaussians
    std::vector<uint8_t> live(3 * ts);
    uint8_t* live_half[2] = {live.data(), live.data() + ts};
    uint8_t* live_row = live.data() + 2 * ts;
    const auto refresh = [&]() {
      bool any = false;
      for (int row = 0; row < ts; ++row) {
        const float* d = done.data() + row * ts;  // each 0 or 1
        float left = 1.0f, right = 1.0f;
        for (int col = 0; col < std::min(kHalf, ts); ++col) left = std::min(left, d[col]);
        for (int col = kHalf; col < ts; ++col) right = std::min(right, d[col]);
        live_half[0][row] = left == 0.0f, live_half[1][row] = right == 0.0f;
        live_row[row] = live_half[0][row] | live_half[1][row];
        any = any || live_row[row];
      }
      return any;
    };
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < n_tiles; ++tile) {
      const int u0 = tile % s.tiles_x * ts, v0 = tile / s.tiles_x * ts;
      for (int i = 0; i < P; ++i) {
        const bool inside = u0 + i % ts < s.width && v0 + i / ts < s.height;
        T[i] = 1.0f;
        done[i] = inside ? 0.0f : 1.0f;  // padding beyond the image edge starts done
        R[i] = G[i] = B[i] = D[i] = best_w[i] = 0.0f;
        best[i] = -1;
        last[i] = 0;
      }
      const int64_t begin = s.offsets[tile], end = s.offsets[tile + 1];
      for (int64_t k = begin; k < end; ++k) {
        if ((k - begin) % 32 == 0 && !refresh()) break;
        const int32_t g = s.ids[k];
        const Splat splat = load_splat(s, g, static_cast<int32_t>(k - begin) + 1);
        const Span span = tile_span(s, g, u0, v0, ts);
        if constexpr (TS == 16) {
          for (int h = first_half_of(span); h <= last_half_of(span); ++h)
            forward_rows<kHalf, kBest>(splat, t, ts, h * kHalf, span.row0, span.row1, u0, v0, live_half[h]);
        } else {
          forward_rows<TS, kBest>(splat, t, ts, 0, span.row0, span.row1, u0, v0, live_row);
        }
      }
      for (int i = 0; i < P; ++i) {
        const int u = u0 + i % ts, v = v0 + i / ts;
        if (u >= s.width || v >= s.height) continue;
        const int64_t p = static_cast<int64_t>(v) * s.width + u;
        rgb[3 * p] = R[i] + T[i] * background[0];
        rgb[3 * p + 1] = G[i] + T[i] * background[1];
        rgb[3 * p + 2] = B[i] + T[i] * background[2];
        depth_out[p] = D[i];
        T_out[p] = T[i];
        if (kBest) best_out[p] = best[i];
        last_out[p] = last[i];
      }
    }
  }
}

// Backward per-pixel state of one tile, row-major with stride ts, and the per-lane gradient
// accumulators of one Gaussian (kChannels rows of ts lanes).
struct BackwardTile {
  float *T, *rest, *gR, *gG, *gB, *gD;
  int32_t* last;
  float* acc;
};

// Accumulates the gradients of Gaussian ``s`` over lanes [lo, lo + W) (W = 0: all ``ts``) of the
// rows among [row0, row1] where some pixel's last contributor lies behind it (``row_last``), and
// adds them to ``out``.
template <int W>
inline void backward_rows(const Splat& s, const BackwardTile& t, int ts, int lo, int row0, int row1, int u0, int v0,
                          const int32_t* row_last, float* out) {
  const int lanes = W > 0 ? W : ts;
  // per-channel lanes, summed after the pixel loop: a reduction inside it stops vectorisation
  float* __restrict a_mx = t.acc;
  float* __restrict a_my = a_mx + lanes;
  float* __restrict a_ca = a_my + lanes;
  float* __restrict a_cb = a_ca + lanes;
  float* __restrict a_cc = a_cb + lanes;
  float* __restrict a_o = a_cc + lanes;
  float* __restrict a_r = a_o + lanes;
  float* __restrict a_g = a_r + lanes;
  float* __restrict a_b = a_g + lanes;
  float* __restrict a_z = a_b + lanes;
  std::fill(t.acc, t.acc + kChannels * lanes, 0.0f);
  bool any = false;
  for (int row = row0; row <= row1; ++row) {
    if (row_last[row] <= s.position) continue;  // no pixel of the row had it among its contributors
    any = true;
    const float dy = static_cast<float>(v0 + row) - s.my;
    const int at = row * ts + lo;
    float* __restrict Tr = t.T + at;
    float* __restrict restr = t.rest + at;
    const float* __restrict gRr = t.gR + at;
    const float* __restrict gGr = t.gG + at;
    const float* __restrict gBr = t.gB + at;
    const float* __restrict gDr = t.gD + at;
    const int32_t* __restrict lastr = t.last + at;
#pragma omp simd
    for (int col = 0; col < lanes; ++col) {
      const float dx = static_cast<float>(u0 + lo + col) - s.mx;
      const float power = gauss_power(s.ca, s.cb, s.cc, dx, dy);
      const float G = exp_approx(power);
      const float oG = s.o * G;
      const float alpha = oG > kMaxAlpha ? kMaxAlpha : oG;
      // before the pixel's last contributor, every Gaussian that counts contributed
      const float used = (s.position < lastr[col]) & (power <= 0.0f) & (oG >= kAlphaThreshold) ? 1.0f : 0.0f;
      const float one_minus = 1.0f - alpha;
      const float T_k = Tr[col] / one_minus;
      const float f = s.red * gRr[col] + s.green * gGr[col] + s.blue * gBr[col] + s.z * gDr[col];
      const float w = used * (alpha * T_k);
      const float d_alpha = T_k * f - restr[col] / one_minus;
      restr[col] += w * f;
      Tr[col] = used != 0.0f ? T_k : Tr[col];
      // clamp_max passes the gradient where its input is <= the maximum
      const float d_opacity = oG <= kMaxAlpha ? used * (d_alpha * G) : 0.0f;
      const float d_power = d_opacity * s.o;  // = dL/dalpha · alpha where unclamped
      a_o[col] += d_opacity;
      a_r[col] += w * gRr[col];
      a_g[col] += w * gGr[col];
      a_b[col] += w * gBr[col];
      a_z[col] += w * gDr[col];
      a_ca[col] += -0.5f * dx * dx * d_power;
      a_cb[col] += -dx * dy * d_power;
      a_cc[col] += -0.5f * dy * dy * d_power;
      // d power / d mean = -(d power / d offset)
      a_mx[col] += (s.ca * dx + s.cb * dy) * d_power;
      a_my[col] += (s.cc * dy + s.cb * dx) * d_power;
    }
  }
  if (!any) return;
  for (int c = 0; c < kChannels; ++c) {
    float sum = 0.0f;
    for (int col = 0; col < lanes; ++col) sum += t.acc[c * lanes + col];
    out[c] += sum;
  }
}

// Walks each tile's list back to front from each pixel's last contributor, recovering the
// transmittance before Gaussian k as T_k = T_(k+1) / (1 - alpha_k), as the reference CUDA
// backward does. With f_k = c_k · dL/drgb + z_k · dL/ddepth and rest_k = Σ_(j>k) w_j f_j +
// T_final · dL/dT:  dL/dalpha_k = T_k f_k - rest_k / (1 - alpha_k).
template <int TS>
void backward_tiles(const Scene& s, int64_t n, int threads, const float* background, const float* T_final,
                    const int32_t* last_in, const float* grad_rgb, const float* grad_depth, const float* grad_T,
                    float* buffers) {
  const int n_tiles = s.tiles_x * s.tiles_y;
#pragma omp parallel num_threads(threads)
  {
    const int ts = TS > 0 ? TS : s.tile_size;
    const int P = ts * ts;
    float* __restrict grads = buffers + static_cast<size_t>(omp_get_thread_num()) * n * kChannels;
    std::fill(grads, grads + n * kChannels, 0.0f);
    std::vector<float> Tcur(P), rest(P), gR(P), gG(P), gB(P), gD(P);
    std::vector<int32_t> last(P);
    std::vector<float> acc(kChannels * ts);
    const BackwardTile t{Tcur.data(), rest.data(), gR.data(), gG.data(), gB.data(), gD.data(), last.data(),
                         acc.data()};
    // the largest ``last`` of the row's left half (last_half[0][row]), right half
    // (last_half[1][row]) and of the whole row (last_row[row])
    std::vector<int32_t> row_last(3 * ts);
    const int32_t* last_half[2] = {row_last.data(), row_last.data() + ts};
    const int32_t* last_row = row_last.data() + 2 * ts;
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < n_tiles; ++tile) {
      const int u0 = tile % s.tiles_x * ts, v0 = tile / s.tiles_x * ts;
      std::fill(row_last.begin(), row_last.end(), 0);
      for (int i = 0; i < P; ++i) {
        const int u = u0 + i % ts, v = v0 + i / ts;
        if (u >= s.width || v >= s.height) {
          Tcur[i] = rest[i] = gR[i] = gG[i] = gB[i] = gD[i] = 0.0f;
          last[i] = 0;
          continue;
        }
        const int64_t p = static_cast<int64_t>(v) * s.width + u;
        Tcur[i] = T_final[p];
        gR[i] = grad_rgb[3 * p];
        gG[i] = grad_rgb[3 * p + 1];
        gB[i] = grad_rgb[3 * p + 2];
        // the final T weighs the background in rgb as well as being an output itself
        rest[i] = T_final[p] * (grad_T[p] + gR[i] * background[0] + gG[i] * background[1] + gB[i] * background[2]);
        gD[i] = grad_depth[p];
        last[i] = last_in[p];
        const int row = i / ts, h = i % ts < kHalf ? 0 : 1;
        row_last[h * ts + row] = std::max(row_last[h * ts + row], last[i]);
        row_last[2 * ts + row] = std::max(row_last[2 * ts + row], last[i]);
      }
      const int32_t max_last = *std::max_element(row_last.begin() + 2 * ts, row_last.end());
      const int64_t begin = s.offsets[tile];
      for (int64_t k = begin + max_last - 1; k >= begin; --k) {
        const int32_t g = s.ids[k];
        const Splat splat = load_splat(s, g, static_cast<int32_t>(k - begin));
        const Span span = tile_span(s, g, u0, v0, ts);
        if (span.row0 > span.row1) continue;
        float* out = grads + static_cast<int64_t>(g) * kChannels;
        if constexpr (TS == 16) {
          for (int h = first_half_of(span); h <= last_half_of(span); ++h)
            backward_rows<kHalf>(splat, t, ts, h * kHalf, span.row0, span.row1, u0, v0, last_half[h], out);
        } else {
          backward_rows<TS>(splat, t, ts, 0, span.row0, span.row1, u0, v0, last_row, out);
        }
      }
    }
  }
}

// The pixel boxes of Gaussians [begin, end) (omnimap_bin_prepare), branch-free so that the loop
// vectorises across them.
void gaussian_boxes(int64_t begin, int64_t end, const float* __restrict means2d, const float* __restrict conics,
                    const float* __restrict opacities, const int32_t* __restrict radii, int width, int height,
                    int32_t* __restrict boxes) {
  const float right = width - 1.0f, bottom = height - 1.0f;
#pragma omp simd
  for (int64_t g = begin; g < end; ++g) {
    const float u = means2d[2 * g], v = means2d[2 * g + 1], r = static_cast<float>(radii[g]);
    float x0 = std::max(std::ceil(u - r), 0.0f), x1 = std::min(std::floor(u + r), right);
    float y0 = std::max(std::ceil(v - r), 0.0f), y1 = std::min(std::floor(v + r), bottom);
    const float ca = conics[3 * g], cb = conics[3 * g + 1], cc = conics[3 * g + 2];
    const float det = ca * cc - cb * cb;
    // alpha >= 1/255  <=>  offsetᵀ conic offset <= 2 ln(255 o): an ellipse with half-widths
    // sqrt(e2 Σxx), sqrt(e2 Σyy), Σ = conic⁻¹ (the margin covers log_approx's ulp)
    const float e2 = 2.0f * log_approx(std::max(255.0f * opacities[g], 1.0f));
    const bool ellipse = (det > 0.0f) & (det <= std::numeric_limits<float>::max());  // also false for NaN
    const float safe_det = ellipse ? det : 1.0f;
    const float hx = std::sqrt(e2 * cc / safe_det) * 1.001f + 0.05f, hy = std::sqrt(e2 * ca / safe_det) * 1.001f + 0.05f;
    x0 = ellipse ? std::max(x0, std::ceil(u - hx)) : x0;
    x1 = ellipse ? std::min(x1, std::floor(u + hx)) : x1;
    y0 = ellipse ? std::max(y0, std::ceil(v - hy)) : y0;
    y1 = ellipse ? std::min(y1, std::floor(v + hy)) : y1;
    const bool keep = (radii[g] > 0) & (x0 <= x1) & (y0 <= y1);
    boxes[4 * g] = keep ? static_cast<int32_t>(x0) : 0;
    boxes[4 * g + 1] = keep ? static_cast<int32_t>(x1) : -1;  // empty
    boxes[4 * g + 2] = keep ? static_cast<int32_t>(y0) : 0;
    boxes[4 * g + 3] = keep ? static_cast<int32_t>(y1) : -1;
  }
}

}  // namespace

extern "C" {

// Pixel boxes of the Gaussians and the tile lists' sizes. A Gaussian's box is its bounding square
// [u - r, u + r] x [v - r, v + r] (r = radius; the reference bins by it) cut to the bounding box
// of the ellipse where its alpha reaches 1/255 (with a margin for rounding), and to the image.
// Writes boxes [N, 4], the kept Gaussians front to back (depth, then index) into order [N],
// and offsets [tiles + 1]; returns the number kept.
int64_t omnimap_bin_prepare(int64_t n, const float* means2d, const float* conics, const float* opacities,
                            const float* depths, const int32_t* radii, int width, int height, int tile_size,
                            int threads, int32_t* boxes, int32_t* order, int64_t* offsets) {
  const int tiles_x = (width + tile_size - 1) / tile_size, tiles_y = (height + tile_size - 1) / tile_size;
  const int tiles = tiles_x * tiles_y;
  const TileOf tile_of(tile_size);
  // each thread counts its Gaussians' tiles here, in index order (the boxes are read once, in
  // sequence; counting in depth order would read them at random)
  std::vector<int64_t> counts(static_cast<size_t>(threads) * tiles, 0);
  // in chunks, each vectorised across its Gaussians (GCC 12 does not vectorise this loop under
  // `omp parallel for simd`)
  constexpr int64_t kChunk = 4096;
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t begin = 0; begin < n; begin += kChunk)
    gaussian_boxes(begin, std::min(n, begin + kChunk), means2d, conics, opacities, radii, width, height, boxes);
#pragma omp parallel num_threads(threads)
  {
    int64_t* count = counts.data() + static_cast<size_t>(omp_get_thread_num()) * tiles;
#pragma omp for schedule(static)
    for (int64_t g = 0; g < n; ++g) {
      const int32_t* box = boxes + 4 * g;
      if (box[0] > box[1]) continue;
      for (int ty = tile_of(box[2]); ty <= tile_of(box[3]); ++ty)
        for (int tx = tile_of(box[0]); tx <= tile_of(box[1]); ++tx) ++count[ty * tiles_x + tx];
    }
  }
  std::vector<uint32_t> keys;
  std::vector<int32_t> kept;
  keys.reserve(n);
  kept.reserve(n);
  for (int64_t g = 0; g < n; ++g) {
    if (boxes[4 * g] <= boxes[4 * g + 1]) {
      keys.push_back(sortable(depths[g]));
      kept.push_back(static_cast<int32_t>(g));
    }
  }
  radix_sort(keys, kept);
  offsets[0] = 0;
  for (int t = 0; t < tiles; ++t) {
    int64_t sum = 0;
    for (int thread = 0; thread < threads; ++thread) sum += counts[static_cast<size_t>(thread) * tiles + t];
    offsets[t + 1] = offsets[t] + sum;
  }
  std::copy(kept.begin(), kept.end(), order);
  return static_cast<int64_t>(kept.size());
}

// Fills ids [M] with each tile's list, front to back, from omnimap_bin_prepare's results: the
// kept Gaussians' tile ranges are gathered into depth order by all threads, then written out in
// one serial pass over them (one pass of M writes is faster than threads that each scan every
// Gaussian for their tiles).
void omnimap_bin_fill(int64_t n_kept, const int32_t* order, const int32_t* boxes, int width, int height,
                      int tile_size, int threads, const int64_t* offsets, int32_t* ids) {
  const int tiles_x = (width + tile_size - 1) / tile_size, tiles_y = (height + tile_size - 1) / tile_size;
  const TileOf tile_of(tile_size);
  std::unique_ptr<int32_t[]> spans(new int32_t[4 * n_kept]);  // tile columns tx0, tx1, rows ty0, ty1
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t k = 0; k < n_kept; ++k) {
    const int32_t* box = boxes + 4 * static_cast<int64_t>(order[k]);
    for (int c = 0; c < 4; ++c) spans[4 * k + c] = tile_of(box[c]);
  }
  std::vector<int64_t> cursor(offsets, offsets + tiles_x * tiles_y);
  for (int64_t k = 0; k < n_kept; ++k) {
    const int32_t* span = &spans[4 * k];
    for (int ty = span[2]; ty <= span[3]; ++ty)
      for (int tx = span[0]; tx <= span[1]; ++tx) ids[cursor[ty * tiles_x + tx]++] = order[k];
  }
}

// Front-to-back compositing over background [3]. Writes rgb [H, W, 3] (Σ w c + T background),
// depth [H, W] (Σ w z), T [H, W] (final transmittance), best [H, W] (Gaussian of the largest w, -1 if none; not
// computed where best is null) and last [H, W] (1 + position in the tile's list of the pixel's
// last contributor, 0 if none).
void omnimap_forward(const float* means2d, const float* conics, const float* opacities, const float* colors,
                     const float* depths, const int32_t* boxes, const int64_t* offsets, const int32_t* ids,
                     int width, int height, int tile_size, int threads, const float* background, float* rgb,
                     float* depth, float* T, int32_t* best, int32_t* last) {
  const Scene s{means2d, conics, opacities, colors, depths, boxes, offsets, ids, width, height, tile_size,
                (width + tile_size - 1) / tile_size, (height + tile_size - 1) / tile_size};
  if (tile_size == 16)
    best ? forward_tiles<16, true>(s, threads, background, rgb, depth, T, best, last)
         : forward_tiles<16, false>(s, threads, background, rgb, depth, T, best, last);
  else
    best ? forward_tiles<0, true>(s, threads, background, rgb, depth, T, best, last)
         : forward_tiles<0, false>(s, threads, background, rgb, depth, T, best, last);
}

// Gradients of a loss w.r.t. the forward's Gaussian inputs, from those of its outputs rgb, depth
// and T (the background's, Σ T dL/drgb, is left to the caller). Writes grad_means2d [N, 2],
// grad_conics [N, 3], grad_opacities [N], grad_colors [N, 3] and grad_depths [N].
void omnimap_backward(int64_t n, const float* means2d, const float* conics, const float* opacities,
                      const float* colors, const float* depths, const int32_t* boxes, const int64_t* offsets,
                      const int32_t* ids, int width, int height, int tile_size, int threads, const float* background,
                      const float* T_final, const int32_t* last, const float* grad_rgb, const float* grad_depth,
                      const float* grad_T, float* grad_means2d, float* grad_conics, float* grad_opacities,
                      float* grad_colors, float* grad_depths) {
  const Scene s{means2d, conics, opacities, colors, depths, boxes, offsets, ids, width, height, tile_size,
                (width + tile_size - 1) / tile_size, (height + tile_size - 1) / tile_size};
  // one gradient buffer per thread, summed below: no atomics in the tile loop
  // (uninitialised: each thread zeroes its own)
  std::unique_ptr<float[]> buffers(new float[static_cast<size_t>(threads) * n * kChannels]);
  if (tile_size == 16)
    backward_tiles<16>(s, n, threads, background, T_final, last, grad_rgb, grad_depth, grad_T, buffers.get());
  else
    backward_tiles<0>(s, n, threads, background, T_final, last, grad_rgb, grad_depth, grad_T, buffers.get());
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t g = 0; g < n; ++g) {
    float sum[kChannels] = {0.0f};
    for (int t = 0; t < threads; ++t)
      for (int c = 0; c < kChannels; ++c) sum[c] += buffers[(static_cast<size_t>(t) * n + g) * kChannels + c];
    grad_means2d[2 * g] = sum[0];
    grad_means2d[2 * g + 1] = sum[1];
    grad_conics[3 * g] = sum[2];
    grad_conics[3 * g + 1] = sum[3];
    grad_conics[3 * g + 2] = sum[4];
    grad_opacities[g] = sum[5];
    grad_colors[3 * g] = sum[6];
    grad_colors[3 * g + 1] = sum[7];
    grad_colors[3 * g + 2] = sum[8];
    grad_depths[g] = sum[9];
  }
}

}  // extern "C"

namespace {

// ---- Projection (EWA, as omnimap_core/gaussians/projection.py) ----------------------------------
// camera: R_cw (row-major 3x3), t_cw, fx, fy, cx, cy, near, lim_x, lim_y (the Jacobian's clamp of
// x/z and y/z). Same expressions, in the same order, as the torch projection; the colours and
// opacities stay in torch (elementwise, cheap there). Scales and the opacity's extent use the
// inline exp / log polynomials (1 ulp), so that the loops over Gaussians vectorise.

inline float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }

// The camera as the projection reads it (see _camera_parameters in cpu_kernel.py).
struct Cam {
  float R0, R1, R2, R3, R4, R5, R6, R7, R8, t0, t1, t2, fx, fy, cx, cy, near_plane, lim_x, lim_y;
};

// A Gaussian's projection and the intermediates its backward needs: scalar members only, so
// that the loops over Gaussians vectorise (GCC gives a struct with array members a per-lane
// array in an `omp simd` loop and then does not vectorise).
struct Projected {
  float p0, p1, p2, zz, xz, yz, tx, ty;
  float W0, W1, W2, W3, W4, W5;  // J R_cw, J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]
  float w, x, y, z, norm;        // the unit quaternion and |q|
  float Q0, Q1, Q2, Q3, Q4, Q5, Q6, Q7, Q8;  // its rotation, row-major
  float s0, s1, s2;
  float M0, M1, M2, M3, M4, M5, M6, M7, M8;  // Q diag(s)
  float A0, A1, A2, A3, A4, A5;  // W M
  float a, b, c, det;            // the 2-D covariance [[a, b], [b, c]] (with the 0.3 px² low-pass)
  bool in_front;
};

// Same expressions, in the same order, as the torch projection.
__attribute__((always_inline)) inline Projected project(const Cam& k, const float* m, const float* q, const float* log_s) {
  Projected P;
  P.p0 = k.R0 * m[0] + k.R1 * m[1] + k.R2 * m[2] + k.t0;
  P.p1 = k.R3 * m[0] + k.R4 * m[1] + k.R5 * m[2] + k.t1;
  P.p2 = k.R6 * m[0] + k.R7 * m[1] + k.R8 * m[2] + k.t2;
  P.in_front = P.p2 > k.near_plane;
  P.zz = P.in_front ? P.p2 : 1.0f;
  P.xz = P.p0 / P.zz, P.yz = P.p1 / P.zz;
  P.tx = clampf(P.xz, -k.lim_x, k.lim_x), P.ty = clampf(P.yz, -k.lim_y, k.lim_y);
  const float J0 = k.fx / P.zz, J1 = -k.fx * P.tx / P.zz, J2 = k.fy / P.zz, J3 = -k.fy * P.ty / P.zz;
  P.W0 = J0 * k.R0 + J1 * k.R6, P.W1 = J0 * k.R1 + J1 * k.R7, P.W2 = J0 * k.R2 + J1 * k.R8;
  P.W3 = J2 * k.R3 + J3 * k.R6, P.W4 = J2 * k.R4 + J3 * k.R7, P.W5 = J2 * k.R5 + J3 * k.R8;
  P.norm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
  const float w = q[0] / P.norm, x = q[1] / P.norm, y = q[2] / P.norm, z = q[3] / P.norm;
  P.w = w, P.x = x, P.y = y, P.z = z;
  P.Q0 = 1 - 2 * (y * y + z * z), P.Q1 = 2 * (x * y - w * z), P.Q2 = 2 * (x * z + w * y);
  P.Q3 = 2 * (x * y + w * z), P.Q4 = 1 - 2 * (x * x + z * z), P.Q5 = 2 * (y * z - w * x);
  P.Q6 = 2 * (x * z - w * y), P.Q7 = 2 * (y * z + w * x), P.Q8 = 1 - 2 * (x * x + y * y);
  P.s0 = exp_approx(log_s[0]), P.s1 = exp_approx(log_s[1]), P.s2 = exp_approx(log_s[2]);
  P.M0 = P.Q0 * P.s0, P.M1 = P.Q1 * P.s1, P.M2 = P.Q2 * P.s2;
  P.M3 = P.Q3 * P.s0, P.M4 = P.Q4 * P.s1, P.M5 = P.Q5 * P.s2;
  P.M6 = P.Q6 * P.s0, P.M7 = P.Q7 * P.s1, P.M8 = P.Q8 * P.s2;
  P.A0 = P.W0 * P.M0 + P.W1 * P.M3 + P.W2 * P.M6, P.A1 = P.W0 * P.M1 + P.W1 * P.M4 + P.W2 * P.M7;
  P.A2 = P.W0 * P.M2 + P.W1 * P.M5 + P.W2 * P.M8, P.A3 = P.W3 * P.M0 + P.W4 * P.M3 + P.W5 * P.M6;
  P.A4 = P.W3 * P.M1 + P.W4 * P.M4 + P.W5 * P.M7, P.A5 = P.W3 * P.M2 + P.W4 * P.M5 + P.W5 * P.M8;
  P.a = P.A0 * P.A0 + P.A1 * P.A1 + P.A2 * P.A2 + 0.3f;
  P.b = P.A0 * P.A3 + P.A1 * P.A4 + P.A2 * P.A5;
  P.c = P.A3 * P.A3 + P.A4 * P.A4 + P.A5 * P.A5 + 0.3f;
  P.det = P.a * P.c - P.b * P.b;
  return P;
}

inline Cam read_camera(const float* camera) {
  Cam k;
  std::memcpy(&k, camera, sizeof k);
  return k;
}

}  // namespace

extern "C" {

// Forward: means2d [N, 2], depths [N], conics [N, 3], radii [N] (0 = culled) of N Gaussians.
void omnimap_project_forward(int64_t n, const float* means, const float* quats, const float* log_scales,
                             const float* opacities, const float* camera, int width, int height, int threads,
                             float* means2d, float* depths, float* conics, int32_t* radii) {
  const Cam k = read_camera(camera);
  const float right = width - 1.0f, bottom = height - 1.0f;
#pragma omp parallel for simd num_threads(threads) schedule(simd:static)
  for (int64_t g = 0; g < n; ++g) {
    const Projected P = project(k, means + 3 * g, quats + 4 * g, log_scales + 3 * g);
    const float u = k.fx * P.xz + k.cx, v = k.fy * P.yz + k.cy;
    means2d[2 * g] = u, means2d[2 * g + 1] = v;
    depths[g] = P.p2;
    conics[3 * g] = P.c / P.det, conics[3 * g + 1] = -P.b / P.det, conics[3 * g + 2] = P.a / P.det;
    const float o = opacities[g];
    const float extent = std::sqrt(2.0f * log_approx(std::max(255.0f * o, 1.0f)));
    const float mid = 0.5f * (P.a + P.c);
    const float lambda_max = mid + std::sqrt(std::max(mid * mid - P.det, 0.0f));
    const float radius = std::ceil(extent * std::sqrt(lambda_max));
    const bool visible = P.in_front & (o >= kAlphaThreshold) & (radius > 0) & (u + radius >= 0) & (u - radius <= right) &
                         (v + radius >= 0) & (v - radius <= bottom);
    radii[g] = visible ? static_cast<int32_t>(std::min(radius, 1073741824.0f)) : 0;
  }
}

// Backward: gradients of means [N, 3], quats [N, 4], log_scales [N, 3] from those of means2d,
// depths and conics. Culled Gaussians (radius 0) get the incoming gradients' image, which the
// compositor leaves at 0 for them.
void omnimap_project_backward(int64_t n, const float* means, const float* quats, const float* log_scales,
                              const float* camera, int threads, const float* grad_means2d,
                              const float* grad_depths, const float* grad_conics, float* grad_means,
                              float* grad_quats, float* grad_log_scales) {
  const Cam k = read_camera(camera);
#pragma omp parallel for simd num_threads(threads) schedule(simd:static)
  for (int64_t g = 0; g < n; ++g) {
    const Projected P = project(k, means + 3 * g, quats + 4 * g, log_scales + 3 * g);
    const float gu = grad_means2d[2 * g], gv = grad_means2d[2 * g + 1];
    const float g0 = grad_conics[3 * g], g1 = grad_conics[3 * g + 1], g2 = grad_conics[3 * g + 2];
    // conic = (c, -b, a) / det, det = a c - b^2
    const float a = P.a, b = P.b, c = P.c, inv = 1.0f / P.det, inv2 = inv * inv;
    const float ga = -c * c * inv2 * g0 + b * c * inv2 * g1 - b * b * inv2 * g2;
    const float gb = 2 * b * c * inv2 * g0 + (-inv - 2 * b * b * inv2) * g1 + 2 * a * b * inv2 * g2;
    const float gc = -b * b * inv2 * g0 + a * b * inv2 * g1 - a * a * inv2 * g2;
    const float gA0 = 2 * ga * P.A0 + gb * P.A3, gA1 = 2 * ga * P.A1 + gb * P.A4, gA2 = 2 * ga * P.A2 + gb * P.A5;
    const float gA3 = 2 * gc * P.A3 + gb * P.A0, gA4 = 2 * gc * P.A4 + gb * P.A1, gA5 = 2 * gc * P.A5 + gb * P.A2;
    // A = W M: dW = dA M^T, dM = W^T dA
    const float gW0 = gA0 * P.M0 + gA1 * P.M1 + gA2 * P.M2, gW1 = gA0 * P.M3 + gA1 * P.M4 + gA2 * P.M5;
    const float gW2 = gA0 * P.M6 + gA1 * P.M7 + gA2 * P.M8, gW3 = gA3 * P.M0 + gA4 * P.M1 + gA5 * P.M2;
    const float gW4 = gA3 * P.M3 + gA4 * P.M4 + gA5 * P.M5, gW5 = gA3 * P.M6 + gA4 * P.M7 + gA5 * P.M8;
    const float gM0 = P.W0 * gA0 + P.W3 * gA3, gM1 = P.W0 * gA1 + P.W3 * gA4, gM2 = P.W0 * gA2 + P.W3 * gA5;
    const float gM3 = P.W1 * gA0 + P.W4 * gA3, gM4 = P.W1 * gA1 + P.W4 * gA4, gM5 = P.W1 * gA2 + P.W4 * gA5;
    const float gM6 = P.W2 * gA0 + P.W5 * gA3, gM7 = P.W2 * gA1 + P.W5 * gA4, gM8 = P.W2 * gA2 + P.W5 * gA5;
    // M = Q diag(s), s = exp(log_s)
    grad_log_scales[3 * g] = (gM0 * P.Q0 + gM3 * P.Q3 + gM6 * P.Q6) * P.s0;
    grad_log_scales[3 * g + 1] = (gM1 * P.Q1 + gM4 * P.Q4 + gM7 * P.Q7) * P.s1;
    grad_log_scales[3 * g + 2] = (gM2 * P.Q2 + gM5 * P.Q5 + gM8 * P.Q8) * P.s2;
    const float gR0 = gM0 * P.s0, gR1 = gM1 * P.s1, gR2 = gM2 * P.s2, gR3 = gM3 * P.s0, gR4 = gM4 * P.s1;
    const float gR5 = gM5 * P.s2, gR6 = gM6 * P.s0, gR7 = gM7 * P.s1, gR8 = gM8 * P.s2;
    const float w = P.w, x = P.x, y = P.y, z = P.z;
    const float gq0 = 2 * (-z * gR1 + y * gR2 + z * gR3 - x * gR5 - y * gR6 + x * gR7);
    const float gq1 = 2 * (y * gR1 + z * gR2 + y * gR3 - 2 * x * gR4 - w * gR5 + z * gR6 + w * gR7 - 2 * x * gR8);
    const float gq2 = 2 * (-2 * y * gR0 + x * gR1 + w * gR2 + x * gR3 + z * gR5 - w * gR6 + z * gR7 - 2 * y * gR8);
    const float gq3 = 2 * (-2 * z * gR0 - w * gR1 + x * gR2 + w * gR3 - 2 * z * gR4 + y * gR5 + x * gR6 + y * gR7);
    // through the normalisation q / |q|
    const float dot = w * gq0 + x * gq1 + y * gq2 + z * gq3;
    grad_quats[4 * g] = (gq0 - w * dot) / P.norm;
    grad_quats[4 * g + 1] = (gq1 - x * dot) / P.norm;
    grad_quats[4 * g + 2] = (gq2 - y * dot) / P.norm;
    grad_quats[4 * g + 3] = (gq3 - z * dot) / P.norm;
    // W = J R_cw -> dJ; J = (fx/zz, -fx tx/zz, fy/zz, -fy ty/zz)
    const float gJ0 = gW0 * k.R0 + gW1 * k.R1 + gW2 * k.R2, gJ1 = gW0 * k.R6 + gW1 * k.R7 + gW2 * k.R8;
    const float gJ2 = gW3 * k.R3 + gW4 * k.R4 + gW5 * k.R5, gJ3 = gW3 * k.R6 + gW4 * k.R7 + gW5 * k.R8;
    const float zz = P.zz, inv_z = 1.0f / zz, inv_z2 = inv_z * inv_z;
    float gzz = -k.fx * inv_z2 * gJ0 + k.fx * P.tx * inv_z2 * gJ1 - k.fy * inv_z2 * gJ2 + k.fy * P.ty * inv_z2 * gJ3;
    const float gtx = -k.fx * inv_z * gJ1, gty = -k.fy * inv_z * gJ3;
    const bool x_inside = (P.xz >= -k.lim_x) & (P.xz <= k.lim_x), y_inside = (P.yz >= -k.lim_y) & (P.yz <= k.lim_y);
    const float gxz = k.fx * gu + (x_inside ? gtx : 0.0f), gyz = k.fy * gv + (y_inside ? gty : 0.0f);
    const float gp0 = gxz * inv_z, gp1 = gyz * inv_z;
    gzz += -P.p0 * inv_z2 * gxz - P.p1 * inv_z2 * gyz;
    const float gp2 = grad_depths[g] + (P.in_front ? gzz : 0.0f);
    grad_means[3 * g] = k.R0 * gp0 + k.R3 * gp1 + k.R6 * gp2;
    grad_means[3 * g + 1] = k.R1 * gp0 + k.R4 * gp1 + k.R7 * gp2;
    grad_means[3 * g + 2] = k.R2 * gp0 + k.R5 * gp1 + k.R8 * gp2;
  }
}

}  // extern "C"
