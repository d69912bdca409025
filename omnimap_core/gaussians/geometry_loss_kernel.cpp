// The depth and normal terms of the Gaussian mapping loss (omnimap_core/gaussians/fused_geometry.py),
// forward and backward in one pass each over the rendered depth: the normals of
// omnimap_core/gaussians/normals.py (central differences of the back-projected points, their cross
// product normalised and flipped to face the camera) and losses.mapping_loss's two means, which
// torch computes in about a hundred image-sized operations each way. Same expressions in the same
// order as the torch code (no -ffast-math, -ffp-contract=off: see native.py); the means' sums are
// accumulated in double per row, so the result does not depend on the thread count. The per-pixel
// arithmetic runs in branch-free loops over a row that the compiler vectorises (each lane the
// scalar expressions), the sums in a plain loop after it, in pixel order.
//
// Images are float32 [H, W] (depth) and [H, W, 3] (normals, interleaved), K's fx, fy, cx, cy.

#include <omp.h>

#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

namespace {

// The normal at inner pixel (u, v) as normals_from_depth computes it, and what its backward
// needs: scalar members only, so that the loops over a row vectorise (GCC does not vectorise a
// struct with array members in an `omp simd` loop).
struct PixelNormal {
  float du0, du1, du2, dv0, dv1, dv2;  // P(u+1) - P(u-1), P(v+1) - P(v-1)
  float n0, n1, n2;                    // the cross product du x dv
  float sq, scale;                     // max(|n|^2, 1e-24) and -valid / sqrt(sq)
  bool clamped;                        // |n|^2 < 1e-24 (no gradient through the norm)
  float out0, out1, out2;              // the unit normal facing the camera, 0 where undefined
};

__attribute__((always_inline)) inline PixelNormal pixel_normal(const float* z, int64_t width, int64_t u, int64_t v,
                                                               const float* a, const float* b) {
  PixelNormal p;
  const int64_t i = v * width + u;
  const float zl = z[i - 1], zr = z[i + 1], zu = z[i - width], zd = z[i + width];
  // x = a(u) z, y = b(v) z: each product rounded, then differenced, as torch does on the planes
  p.du0 = a[u + 1] * zr - a[u - 1] * zl;
  p.du1 = b[v] * zr - b[v] * zl;
  p.du2 = zr - zl;
  p.dv0 = a[u] * zd - a[u] * zu;
  p.dv1 = b[v + 1] * zd - b[v - 1] * zu;
  p.dv2 = zd - zu;
  p.n0 = p.du1 * p.dv2 - p.du2 * p.dv1;
  p.n1 = p.du2 * p.dv0 - p.du0 * p.dv2;
  p.n2 = p.du0 * p.dv1 - p.du1 * p.dv0;
  const bool valid = (z[i] > 0.0f) & (zr > 0.0f) & (zl > 0.0f) & (zd > 0.0f) & (zu > 0.0f);
  const float squared = p.n0 * p.n0 + p.n1 * p.n1 + p.n2 * p.n2;
  p.clamped = !(squared >= 1e-24f);
  p.sq = p.clamped ? 1e-24f : squared;
  p.scale = -(valid ? 1.0f : 0.0f) / std::sqrt(p.sq);
  p.out0 = p.n0 * p.scale, p.out1 = p.n1 * p.scale, p.out2 = p.n2 * p.scale;
  return p;
}

inline bool nonzero3(float x, float y, float z) { return (x != 0.0f) | (y != 0.0f) | (z != 0.0f); }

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
#pragma omp parallel num_threads(threads)
  {
    // one row's terms (0 where a pixel does not count) and whether each pixel counts
    std::vector<float> depth_term(width), normal_term(width, 0.0f);
    std::vector<char> depth_counts(width), normal_counts(width, 0);
#pragma omp for schedule(static)
    for (int64_t v = 0; v < height; ++v) {
      const float* rd = render_depth + v * width;
      const float* td = target_depth + v * width;
#pragma omp simd
      for (int64_t u = 0; u < width; ++u) {
        const bool counts = td[u] > 0.0f;
        depth_term[u] = counts ? std::fabs(rd[u] - td[u]) : 0.0f;
        depth_counts[u] = counts;
      }
      const bool inner_row = v > 0 && v < height - 1;  // the normals' zero border
      if (inner_row) {
#pragma omp simd
        for (int64_t u = 1; u < width - 1; ++u) {
          const PixelNormal p = pixel_normal(render_depth, width, u, v, a.data(), b.data());
          const float* t = target_normals + 3 * (v * width + u);
          const bool counts = nonzero3(p.out0, p.out1, p.out2) & nonzero3(t[0], t[1], t[2]);
          const float cosine = p.out0 * t[0] + p.out1 * t[1] + p.out2 * t[2];
          normal_term[u] = counts ? 1.0f - cosine : 0.0f;
          normal_counts[u] = counts;
        }
      }
      double depth_sum = 0.0, depth_count = 0.0, normal_sum = 0.0, normal_count = 0.0;
      for (int64_t u = 0; u < width; ++u) {
        if (depth_counts[u]) depth_sum += depth_term[u], depth_count += 1.0;
        if (inner_row && normal_counts[u]) normal_sum += normal_term[u], normal_count += 1.0;
      }
      rows[4 * v] = depth_sum, rows[4 * v + 1] = depth_count, rows[4 * v + 2] = normal_sum, rows[4 * v + 3] = normal_count;
    }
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
  // (0 on the border: written below, the inner pixels in the first loop)
  const int64_t n = height * width;
  std::unique_ptr<float[]> right(new float[n]), left(new float[n]), down(new float[n]), up(new float[n]);
  float *to_right = right.get(), *to_left = left.get(), *to_down = down.get(), *to_up = up.get();
  auto clear = [&](int64_t i) { to_right[i] = to_left[i] = to_down[i] = to_up[i] = 0.0f; };
  for (int64_t u = 0; u < width; ++u) clear(u), clear((height - 1) * width + u);
  for (int64_t v = 1; v < height - 1; ++v) clear(v * width), clear(v * width + width - 1);
  // the depth term's gradient at pixel i
  auto depth_grad = [&](int64_t i) {
    const float difference = render_depth[i] - target_depth[i];
    const float sign = difference > 0.0f ? 1.0f : (difference < 0.0f ? -1.0f : 0.0f);
    return target_depth[i] > 0.0f ? depth_weight * sign : 0.0f;
  };
#pragma omp parallel num_threads(threads)
  {
#pragma omp for schedule(static)
    for (int64_t v = 1; v < height - 1; ++v) {
#pragma omp simd
      for (int64_t u = 1; u < width - 1; ++u) {
        const int64_t i = v * width + u;
        const PixelNormal p = pixel_normal(render_depth, width, u, v, a.data(), b.data());
        const float* t = target_normals + 3 * i;
        const bool counts = nonzero3(p.out0, p.out1, p.out2) & nonzero3(t[0], t[1], t[2]);
        // d(1 - out·t)/d out = -t; out = n scale, scale = -valid / sqrt(sq), sq = |n|^2 (unclamped)
        const float g_out0 = -normal_weight * t[0], g_out1 = -normal_weight * t[1], g_out2 = -normal_weight * t[2];
        const float g_scale = g_out0 * p.n0 + g_out1 * p.n1 + g_out2 * p.n2;
        // d scale / d sq = valid / (2 sq sqrt(sq)) = -scale / (2 sq)
        const float g_sq = p.clamped ? 0.0f : g_scale * (-p.scale / (2.0f * p.sq));
        const float g_n0 = g_out0 * p.scale + g_sq * 2.0f * p.n0;
        const float g_n1 = g_out1 * p.scale + g_sq * 2.0f * p.n1;
        const float g_n2 = g_out2 * p.scale + g_sq * 2.0f * p.n2;
        // n = du x dv
        const float g_du0 = -g_n1 * p.dv2 + g_n2 * p.dv1, g_du1 = g_n0 * p.dv2 - g_n2 * p.dv0,
                    g_du2 = -g_n0 * p.dv1 + g_n1 * p.dv0;
        const float g_dv0 = g_n1 * p.du2 - g_n2 * p.du1, g_dv1 = -g_n0 * p.du2 + g_n2 * p.du0,
                    g_dv2 = g_n0 * p.du1 - g_n1 * p.du0;
        to_right[i] = counts ? g_du0 * a[u + 1] + g_du1 * b[v] + g_du2 : 0.0f;
        to_left[i] = counts ? -(g_du0 * a[u - 1] + g_du1 * b[v] + g_du2) : 0.0f;
        to_down[i] = counts ? g_dv0 * a[u] + g_dv1 * b[v + 1] + g_dv2 : 0.0f;
        to_up[i] = counts ? -(g_dv0 * a[u] + g_dv1 * b[v - 1] + g_dv2) : 0.0f;
      }
    }
    // every pixel gathers from its four neighbours (no two threads write one pixel), in the order
    // right, left, down, up; a neighbour outside the image adds nothing (not even +0, which would
    // turn a -0 gradient into +0)
#pragma omp for schedule(static)
    for (int64_t v = 0; v < height; ++v) {
      auto gather = [&](int64_t u) {
        const int64_t i = v * width + u;
        float g = depth_grad(i);
        if (u > 0) g += to_right[i - 1];
        if (u < width - 1) g += to_left[i + 1];
        if (v > 0) g += to_down[i - width];
        if (v < height - 1) g += to_up[i + width];
        grad[i] = g;
      };
      if (v == 0 || v == height - 1 || width < 3) {
        for (int64_t u = 0; u < width; ++u) gather(u);
        continue;
      }
      gather(0);
#pragma omp simd
      for (int64_t u = 1; u < width - 1; ++u) {
        const int64_t i = v * width + u;
        grad[i] = depth_grad(i) + to_right[i - 1] + to_left[i + 1] + to_down[i - width] + to_up[i + width];
      }
      gather(width - 1);
    }
  }
}

}  // extern "C"
