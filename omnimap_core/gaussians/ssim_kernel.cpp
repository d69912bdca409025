// The fused SSIM of the Gaussian mapping loss (omnimap_core/gaussians/fused_ssim.py): forward and
// backward of pytorch_msssim.ssim as losses.ssim_rgb calls it (valid filtering with a separable
// Gaussian window, data range 1), tested against it. Plain C++ called through ctypes on float32
// [H, W, C] images with interleaved channels, as the renders are: filtering along a row of such an
// image is a correlation of the flat row with the taps `channels` floats apart, and filtering
// along a column is one of whole rows, so no channel-major copy is needed.
//
// Rounding follows the torch expressions (no -ffast-math, -ffp-contract=off: see native.py). The
// filters accumulate tap by tap with an explicit fused multiply-add, as torch's CPU convolutions
// do (measured: the SSIM values then agree with torch's to an ulp or two). With a separate
// multiply and add the result lands ~3x further from float64 than torch's on flat image regions,
// where E[X^2] - mu^2 cancels. (std::fma is a libm call where the build targets no FMA: right,
// but slower.) The render's and the target's statistics go through the same functions in the
// same order, so identical images give an SSIM of exactly 1 and a gradient of exactly 0.
//
// Parallelism: OpenMP over output rows; every row's sums stay in that row, so the result does
// not depend on the thread count.

#include <omp.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// out[m] = sum_k w[k] * in[m + k * stride] for m < n: the valid correlation of a row whose
// neighbouring samples lie `stride` floats apart. k is the outer loop, so every out[m] sums in
// the order k = 0, 1, ... (as a direct convolution does) and the loop over m vectorises.
inline void correlate(const float* in, int64_t n, int64_t stride, const float* w, int64_t window, float* out) {
  for (int64_t m = 0; m < n; ++m) out[m] = w[0] * in[m];
  for (int64_t k = 1; k < window; ++k) {
    const float wk = w[k];
    const float* src = in + k * stride;
    for (int64_t m = 0; m < n; ++m) out[m] = std::fma(wk, src[m], out[m]);
  }
}

// The transpose of `correlate`: out[m + k * stride] += w[k] * in[m] for m < n, into a row of
// n + (window - 1) * stride floats that this sets (a "full" correlation with zero padding).
inline void correlate_transposed(const float* in, int64_t n, int64_t stride, const float* w, int64_t window,
                                 float* out) {
  const int64_t full = n + (window - 1) * stride;
  for (int64_t m = 0; m < full; ++m) out[m] = 0.0f;
  for (int64_t k = 0; k < window; ++k) {
    const float wk = w[k];
    float* dst = out + k * stride;
    for (int64_t m = 0; m < n; ++m) dst[m] = std::fma(wk, in[m], dst[m]);
  }
}

// Column sums of output row i: v = sum_k w[k] a[i + k], vv = sum_k w[k] (a a)[i + k] and, where b
// is given, vb = sum_k w[k] (a b)[i + k], over rows of `length` floats. The products are rounded
// before they are weighted, as torch filters the tensors X * X and X * Y.
inline void column_sums(const float* a, const float* b, int64_t i, int64_t length, const float* w, int64_t window,
                        float* v, float* vv, float* vb) {
  const float* a0 = a + i * length;
  for (int64_t m = 0; m < length; ++m) {
    v[m] = w[0] * a0[m];
    vv[m] = w[0] * (a0[m] * a0[m]);
  }
  if (b != nullptr) {
    const float* b0 = b + i * length;
    for (int64_t m = 0; m < length; ++m) vb[m] = w[0] * (a0[m] * b0[m]);
  }
  for (int64_t k = 1; k < window; ++k) {
    const float wk = w[k];
    const float* ak = a + (i + k) * length;
    for (int64_t m = 0; m < length; ++m) {
      v[m] = std::fma(wk, ak[m], v[m]);
      vv[m] = std::fma(wk, ak[m] * ak[m], vv[m]);
    }
    if (b != nullptr) {
      const float* bk = b + (i + k) * length;
      for (int64_t m = 0; m < length; ++m) vb[m] = std::fma(wk, ak[m] * bk[m], vb[m]);
    }
  }
}

// One output row's SSIM s [n] from the render's filtered mx, E[X^2], E[XY] and the target's mu
// and sigma^2 there, and with kPartials its partials d_mu, d_xx, d_xy (omnimap_ssim_forward). The
// arrays do not overlap, which lets the loop (six divisions an element) vectorise.
template <bool kPartials>
void ssim_row(int64_t n, const float* __restrict mx, const float* __restrict exx, const float* __restrict exy,
              const float* __restrict mu_y, const float* __restrict sigma_yy, float C1, float C2, float* __restrict s,
              float* __restrict d_mu, float* __restrict d_xx, float* __restrict d_xy) {
#pragma omp simd
  for (int64_t m = 0; m < n; ++m) {
    const float mu1 = mx[m], mu2 = mu_y[m];
    const float mu1_mu2 = mu1 * mu2;
    const float s_xx = exx[m] - mu1 * mu1, s_xy = exy[m] - mu1_mu2;
    const float b1 = mu1 * mu1 + mu2 * mu2 + C1, b2 = s_xx + sigma_yy[m] + C2;
    const float cs = (2.0f * s_xy + C2) / b2;
    const float l = (2.0f * mu1_mu2 + C1) / b1;
    const float value = l * cs;
    s[m] = value;
    if constexpr (kPartials) {
      // dl/dmu_x = 2 (mu_y - l mu_x) / b1; dcs/dmu_x = 2 (cs mu_x - mu_y) / b2 (b2 holds -mu_x^2)
      d_mu[m] = cs * (2.0f * (mu2 - l * mu1) / b1) + l * (2.0f * (cs * mu1 - mu2) / b2);
      d_xx[m] = -value / b2;
      d_xy[m] = 2.0f * l / b2;
    }
  }
}

}  // namespace

extern "C" {

// The target's local statistics: mu [Ho, Wo, C] (the filtered image) and sigma_sq [Ho, Wo, C]
// (the filtered square minus mu^2) of y [H, W, C], Ho = H - window + 1, Wo = W - window + 1.
void omnimap_ssim_statistics(int64_t height, int64_t width, int64_t channels, int64_t window, const float* w,
                             const float* y, int threads, float* mu, float* sigma_sq) {
  const int64_t length = width * channels, out_rows = height - window + 1;
  const int64_t out_length = (width - window + 1) * channels;
#pragma omp parallel num_threads(threads)
  {
    std::vector<float> v(length), vv(length), square(out_length);
#pragma omp for schedule(static)
    for (int64_t i = 0; i < out_rows; ++i) {
      column_sums(y, nullptr, i, length, w, window, v.data(), vv.data(), nullptr);
      float* mu_row = mu + i * out_length;
      float* sigma_row = sigma_sq + i * out_length;
      correlate(v.data(), out_length, channels, w, window, mu_row);
      correlate(vv.data(), out_length, channels, w, window, square.data());
      for (int64_t m = 0; m < out_length; ++m) sigma_row[m] = square[m] - mu_row[m] * mu_row[m];
    }
  }
}

// Mean SSIM of x [H, W, C] against the target y with its statistics (omnimap_ssim_statistics), as
// pytorch_msssim computes it: per output position
//   S = l cs,  l = (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1),  cs = (2 s_xy + C2) / (s_xx + s_yy + C2),
// with s_xx = E[X^2] - mu_x^2 and s_xy = E[XY] - mu_x mu_y (E: the filter), averaged over positions
// and channels. Where d_mu is given, writes the partials of S at every output position in
// d_mu, d_xx, d_xy [Ho, Wo, C]: dS/dmu_x, dS/dE[X^2], dS/dE[XY].
double omnimap_ssim_forward(int64_t height, int64_t width, int64_t channels, int64_t window, const float* w,
                            const float* x, const float* y, const float* mu_y, const float* sigma_yy, double c1,
                            double c2, int threads, float* d_mu, float* d_xx, float* d_xy) {
  const int64_t length = width * channels, out_rows = height - window + 1;
  const int64_t out_length = (width - window + 1) * channels;
  const float C1 = static_cast<float>(c1), C2 = static_cast<float>(c2);
  std::vector<double> row_sums(out_rows);
#pragma omp parallel num_threads(threads)
  {
    std::vector<float> v(length), vv(length), vy(length), mx(out_length), exx(out_length), exy(out_length),
        s(out_length);
#pragma omp for schedule(static)
    for (int64_t i = 0; i < out_rows; ++i) {
      column_sums(x, y, i, length, w, window, v.data(), vv.data(), vy.data());
      correlate(v.data(), out_length, channels, w, window, mx.data());
      correlate(vv.data(), out_length, channels, w, window, exx.data());
      correlate(vy.data(), out_length, channels, w, window, exy.data());
      const int64_t row = i * out_length;
      if (d_mu != nullptr)
        ssim_row<true>(out_length, mx.data(), exx.data(), exy.data(), mu_y + row, sigma_yy + row, C1, C2, s.data(),
                       d_mu + row, d_xx + row, d_xy + row);
      else
        ssim_row<false>(out_length, mx.data(), exx.data(), exy.data(), mu_y + row, sigma_yy + row, C1, C2, s.data(),
                        nullptr, nullptr, nullptr);
      double sum = 0.0;
      for (int64_t m = 0; m < out_length; ++m) sum += s[m];
      row_sums[i] = sum;
    }
  }
  double total = 0.0;
  for (int64_t i = 0; i < out_rows; ++i) total += row_sums[i];
  return total / static_cast<double>(out_rows * out_length);
}

// grad [H, W, C] = scale (G^T d_mu + 2 x G^T d_xx + y G^T d_xy), G^T the transpose of the valid
// filtering, from the partials of omnimap_ssim_forward; scale is the upstream gradient over the
// number of averaged positions. Each output row gathers the partials' rows whose windows cover
// it, then undoes the row filtering, so no row is written by two threads.
void omnimap_ssim_backward(int64_t height, int64_t width, int64_t channels, int64_t window, const float* w,
                           const float* x, const float* y, const float* d_mu, const float* d_xx, const float* d_xy,
                           double scale, int threads, float* grad) {
  const int64_t length = width * channels, out_rows = height - window + 1;
  const int64_t out_length = (width - window + 1) * channels;
  const float g = static_cast<float>(scale);
  const float* partials[3] = {d_mu, d_xx, d_xy};
#pragma omp parallel num_threads(threads)
  {
    std::vector<float> column(out_length), full[3] = {std::vector<float>(length), std::vector<float>(length),
                                                      std::vector<float>(length)};
#pragma omp for schedule(static)
    for (int64_t r = 0; r < height; ++r) {
      // output rows i with r - window < i <= r, each with weight w[r - i]
      const int64_t first = r - window + 1 > 0 ? r - window + 1 : 0, last = r < out_rows - 1 ? r : out_rows - 1;
      for (int p = 0; p < 3; ++p) {
        for (int64_t m = 0; m < out_length; ++m) column[m] = 0.0f;
        for (int64_t i = first; i <= last; ++i) {
          const float wk = w[r - i];
          const float* src = partials[p] + i * out_length;
          for (int64_t m = 0; m < out_length; ++m) column[m] = std::fma(wk, src[m], column[m]);
        }
        correlate_transposed(column.data(), out_length, channels, w, window, full[p].data());
      }
      const float* xr = x + r * length;
      const float* yr = y + r * length;
      float* out = grad + r * length;
      for (int64_t m = 0; m < length; ++m)
        out[m] = g * (full[0][m] + 2.0f * xr[m] * full[1][m] + yr[m] * full[2][m]);
    }
  }
}

}  // extern "C"
