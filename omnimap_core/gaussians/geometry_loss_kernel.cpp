// The depth and normal terms of the Gaussian mapping loss (omnimap_core/gaussians/fused_geometry.py),
// forward and backward in one pass each over the rendered depth: the normals of
// omnimap_core/gaussians/normals.py (central differences of the back-projected points, their cross
// product normalised and flipped to face the camera) and losses.mapping_loss's two means, which
// torch computes in about a hundred image-sized operations each way. Same expressions in the same
// order as the torch code (no -ffast-math, -ffp-contract=off: see native.py); the means' sums are
// accumulated in double per row, so the result does not depend on the thread count.
//
// Images are float32 [H, W] (depth) and [H, W, 3] (normals, interleaved), K's fx, fy, cx, cy.

#include <omp.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// The normal at inner pixel (u, v) as normals_from_depth computes it, and what its backward needs.
struct PixelNormal {
  float du[3], dv[3];  // P(u+1) - P(u-1), P(v+1) - P(v-1)
  float n[3];          // the cross product du x dv
  float sq, scale;     // max(|n|^2, 1e-24) and -valid / sqrt(sq)
  bool clamped;        // |n|^2 < 1e-24 (no gradient through the norm)
  float out[3];        // the unit normal facing the camera, 0 where undefined
};

inline void pixel_normal(const float* z, int64_t width, int64_t u, int64_t v, const float* a, const float* b,
                         PixelNormal& p) {
  const int64_t i = v * width + u;
  const float zl = z[i - 1], zr = z[i + 1], zu = z[i - width], zd = z[i + width];
  // x = a(u) z, y = b(v) z: each product rounded, then differenced, as torch does on the planes
  p.du[0] = a[u + 1] * zr - a[u - 1] * zl;
  p.du[1] = b[v] * zr - b[v] * zl;
  p.du[2] = zr - zl;
  p.dv[0] = a[u] * zd - a[u] * zu;
  p.dv[1] = b[v + 1] * zd - b[v - 1] * zu;
  p.dv[2] = zd - zu;
  p.n[0] = p.du[1] * p.dv[2] - p.du[2] * p.dv[1];
  p.n[1] = p.du[2] * p.dv[0] - p.du[0] * p.dv[2];
  p.n[2] = p.du[0] * p.dv[1] - p.du[1] * p.dv[0];
  const bool valid = z[i] > 0.0f && zr > 0.0f && zl > 0.0f && zd > 0.0f && zu > 0.0f;
  const float squared = p.n[0] * p.n[0] + p.n[1] * p.n[1] + p.n[2] * p.n[2];
  p.clamped = !(squared >= 1e-24f);
  p.sq = p.clamped ? 1e-24f : squared;
  p.scale = -(valid ? 1.0f : 0.0f) / std::sqrt(p.sq);
  for (int c = 0; c < 3; ++c) p.out[c] = p.n[c] * p.scale;
}

inline bool nonzero3(const float* n) { return n[0] != 0.0f || n[1] != 0.0f || n[2] != 0.0f; }

// a(u) = (u - cx) / fx and b(v) = (v - cy) / fy, as normals_from_depth computes them in float32.
void ray_slopes(int64_t width, int64_t height, const float* K, std::vector<float>& a, std::vector<float>& b) {
  a.resize(width);
  b.resize(height);
  for (int64_t u = 0; u < width; ++u) a[u] = (static_cast<float>(u) - K[2]) / K[0];
  for (int64_t v = 0; v < height; ++v) b[v] = (static_cast<float>(v) - K[3]) / K[1];
}

}  // namespace

extern "C" {

// sums [4] (double): Σ |rd - td| over td > 0, the count of those pixels, Σ (1 - cos) over the
// pixels where both normals are defined, and their count.
void omnimap_geometry_loss_forward(int64_t height, int64_t width, const float* K, const float* render_depth,
                                   const float* target_depth, const float* target_normals, int threads, double* sums) {
  std::vector<float> a, b;
  ray_slopes(width, height, K, a, b);
  std::vector<double> rows(4 * height, 0.0);
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t v = 0; v < height; ++v) {
    double depth_sum = 0.0, depth_count = 0.0, normal_sum = 0.0, normal_count = 0.0;
    for (int64_t u = 0; u < width; ++u) {
      const int64_t i = v * width + u;
      if (target_depth[i] > 0.0f) {
        depth_sum += std::fabs(render_depth[i] - target_depth[i]);
        depth_count += 1.0;
      }
      if (v == 0 || v == height - 1 || u == 0 || u == width - 1) continue;  // the normals' zero border
      PixelNormal p;
      pixel_normal(render_depth, width, u, v, a.data(), b.data(), p);
      const float* t = target_normals + 3 * i;
      if (!nonzero3(p.out) || !nonzero3(t)) continue;
      const float cosine = p.out[0] * t[0] + p.out[1] * t[1] + p.out[2] * t[2];
      normal_sum += 1.0f - cosine;
      normal_count += 1.0;
    }
    rows[4 * v] = depth_sum, rows[4 * v + 1] = depth_count, rows[4 * v + 2] = normal_sum, rows[4 * v + 3] = normal_count;
  }
  for (int k = 0; k < 4; ++k) sums[k] = 0.0;
  for (int64_t v = 0; v < height; ++v)
    for (int k = 0; k < 4; ++k) sums[k] += rows[4 * v + k];
}

// grad [H, W]: the gradient of depth_weight · depth term + normal_weight · normal term w.r.t. the
// rendered depth, where the weights already include the means' 1 / count.
void omnimap_geometry_loss_backward(int64_t height, int64_t width, const float* K, const float* render_depth,
                                    const float* target_depth, const float* target_normals, float depth_weight,
                                    float normal_weight, int threads, float* grad) {
  std::vector<float> a, b;
  ray_slopes(width, height, K, a, b);
  // what each inner pixel's normal passes to its right, left, lower and upper neighbour's depth
  const int64_t n = height * width;
  std::vector<float> to_right(n, 0.0f), to_left(n, 0.0f), to_down(n, 0.0f), to_up(n, 0.0f);
#pragma omp parallel num_threads(threads)
  {
#pragma omp for schedule(static)
    for (int64_t v = 1; v < height - 1; ++v) {
      for (int64_t u = 1; u < width - 1; ++u) {
        const int64_t i = v * width + u;
        PixelNormal p;
        pixel_normal(render_depth, width, u, v, a.data(), b.data(), p);
        const float* t = target_normals + 3 * i;
        if (!nonzero3(p.out) || !nonzero3(t)) continue;
        // d(1 - out·t)/d out = -t; out = n scale, scale = -valid / sqrt(sq), sq = |n|^2 (unclamped)
        float g_out[3], g_n[3];
        float g_scale = 0.0f;
        for (int c = 0; c < 3; ++c) {
          g_out[c] = -normal_weight * t[c];
          g_scale += g_out[c] * p.n[c];
        }
        // d scale / d sq = valid / (2 sq sqrt(sq)) = -scale / (2 sq)
        const float g_sq = p.clamped ? 0.0f : g_scale * (-p.scale / (2.0f * p.sq));
        for (int c = 0; c < 3; ++c) g_n[c] = g_out[c] * p.scale + g_sq * 2.0f * p.n[c];
        // n = du x dv
        const float g_du[3] = {-g_n[1] * p.dv[2] + g_n[2] * p.dv[1], g_n[0] * p.dv[2] - g_n[2] * p.dv[0],
                               -g_n[0] * p.dv[1] + g_n[1] * p.dv[0]};
        const float g_dv[3] = {g_n[1] * p.du[2] - g_n[2] * p.du[1], -g_n[0] * p.du[2] + g_n[2] * p.du[0],
                               g_n[0] * p.du[1] - g_n[1] * p.du[0]};
        to_right[i] = g_du[0] * a[u + 1] + g_du[1] * b[v] + g_du[2];
        to_left[i] = -(g_du[0] * a[u - 1] + g_du[1] * b[v] + g_du[2]);
        to_down[i] = g_dv[0] * a[u] + g_dv[1] * b[v + 1] + g_dv[2];
        to_up[i] = -(g_dv[0] * a[u] + g_dv[1] * b[v - 1] + g_dv[2]);
      }
    }
    // every pixel gathers from its four neighbours (no two threads write one pixel)
#pragma omp for schedule(static)
    for (int64_t v = 0; v < height; ++v) {
      for (int64_t u = 0; u < width; ++u) {
        const int64_t i = v * width + u;
        const float difference = render_depth[i] - target_depth[i];
        const float sign = difference > 0.0f ? 1.0f : (difference < 0.0f ? -1.0f : 0.0f);
        float g = target_depth[i] > 0.0f ? depth_weight * sign : 0.0f;
        if (u > 0) g += to_right[i - 1];
        if (u < width - 1) g += to_left[i + 1];
        if (v > 0) g += to_down[i - width];
        if (v < height - 1) g += to_up[i + width];
        grad[i] = g;
      }
    }
  }
}

}  // extern "C"
