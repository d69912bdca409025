// The per-frame hot loops of the instance fusion, compiled (omnimap_core/semantics/fusion_kernel.py):
// the voxels of a frame's depth, the voxel regions of its masks with their depth outliers removed, and the counting
// update of the instance counting sensor model. Each function computes exactly what its numpy
// reference in fusion.py / instance_voxels.py computes (tested against it); the numpy path runs
// where this cannot be compiled. Plain C++ called through ctypes (no torch headers).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// np.median of a non-empty float32 array, as (lower + upper) / 2 of the two middle values in double
double median(std::vector<float>& values) {
  const size_t n = values.size(), lo = (n - 1) / 2, hi = n / 2;
  std::nth_element(values.begin(), values.begin() + hi, values.end());
  const float upper = values[hi];
  float lower = upper;
  if (lo != hi) lower = *std::max_element(values.begin(), values.begin() + hi);
  return (static_cast<double>(lower) + static_cast<double>(upper)) / 2.0;
}

// argmax over a voxel's slot counts (first maximum), -1 when no slot has a count
inline int64_t slot_argmax(const int64_t* ids, const int64_t* counts, int slots) {
  int best = 0;
  for (int j = 1; j < slots; ++j)
    if (counts[j] > counts[best]) best = j;
  return counts[best] > 0 ? ids[best] : -1;
}

}  // namespace

extern "C" {

// Regions of ``n_masks`` masks (uint8 [n_masks, pixels], images ``width`` wide) as sorted unique
// keys mask * box_size + voxel, where ``voxels`` [pixels] is each pixel's voxel index in the
// frame's box (-1: no depth). A mask's pixels whose depth is further than
// max(sigmas * 1.4826 * MAD, min_spread) from the mask's median depth are left out. Writes at
// most the masks' pixel count keys; returns how many.
int64_t omnimap_mask_regions(int64_t n_masks, const uint8_t* masks, int64_t pixels, int64_t width, const float* depth,
                             const int64_t* voxels, int64_t box_size, double sigmas, double min_spread,
                             int64_t* out) {
  int64_t written = 0;
  std::vector<int64_t> index, region;
  std::vector<float> d, deviation, scratch;
  std::vector<uint8_t> kept(pixels, 0);
  for (int64_t k = 0; k < n_masks; ++k) {
    const uint8_t* mask = masks + k * pixels;
    index.clear();
    d.clear();
    for (int64_t p = 0; p < pixels; ++p)
      if (mask[p] && voxels[p] >= 0) {
        index.push_back(p);
        d.push_back(depth[p]);
      }
    if (index.empty()) continue;
    scratch.assign(d.begin(), d.end());
    const float centre = static_cast<float>(median(scratch));  // numpy: float32 array - Python float
    deviation.resize(d.size());
    for (size_t i = 0; i < d.size(); ++i) deviation[i] = std::fabs(d[i] - centre);
    scratch.assign(deviation.begin(), deviation.end());
    const float spread = static_cast<float>(std::max(sigmas * 1.4826 * median(scratch), min_spread));
    region.clear();
    for (size_t i = 0; i < d.size(); ++i) {
      if (!(deviation[i] <= spread)) continue;
      const int64_t p = index[i], voxel = voxels[p];
      kept[p] = 1;
      // raster order: a kept left or upper neighbour in the same voxel has already put it in
      if (p % width != 0 && kept[p - 1] && voxels[p - 1] == voxel) continue;
      if (p >= width && kept[p - width] && voxels[p - width] == voxel) continue;
      region.push_back(voxel);
    }
    for (const int64_t p : index) kept[p] = 0;
    std::sort(region.begin(), region.end());
    const auto end = std::unique(region.begin(), region.end());
    for (auto it = region.begin(); it != end; ++it) out[written++] = k * box_size + *it;
  }
  return written;
}

// The sorted unique voxel indices of every pixel with depth (``voxels`` [pixels], -1: none; each
// < box_size) of an image ``width`` wide: the voxels the frame's depth lands in. A box at most a
// few times the image is marked in a byte map and read in order, a larger one sorted. Writes at
// most ``pixels``; returns how many.
int64_t omnimap_frame_voxels(int64_t pixels, int64_t width, const int64_t* voxels, int64_t box_size, int64_t* out) {
  int64_t written = 0;
  if (box_size <= 16 * pixels) {
    std::vector<uint8_t> hit(box_size, 0);
    for (int64_t p = 0; p < pixels; ++p)
      if (voxels[p] >= 0) hit[voxels[p]] = 1;
    for (int64_t v = 0; v < box_size; ++v)
      if (hit[v]) out[written++] = v;
    return written;
  }
  for (int64_t p = 0; p < pixels; ++p) {
    const int64_t voxel = voxels[p];
    if (voxel < 0) continue;
    // raster order: a left or upper neighbour in the same voxel has already put it in
    if (p % width != 0 && voxels[p - 1] == voxel) continue;
    if (p >= width && voxels[p - width] == voxel) continue;
    out[written++] = voxel;
  }
  std::sort(out, out + written);
  return std::unique(out, out + written) - out;
}

// hits[γ] += 1 for each of ``n`` table rows (-1: skipped) whose argmax id (first maximum slot
// count) is γ < num_ids.
void omnimap_count_labels(int64_t n, const int64_t* rows, int slots, const int64_t* slot_ids, const int64_t* slot_counts,
                          int64_t num_ids, int64_t* hits) {
  for (int64_t i = 0; i < n; ++i) {
    if (rows[i] < 0) continue;
    const int64_t id = slot_argmax(slot_ids + rows[i] * slots, slot_counts + rows[i] * slots, slots);
    if (id >= 0 && id < num_ids) hits[id] += 1;
  }
}

// One observation per (row, id) pair, in order (Eq. count with the slot policy of
// InstanceVoxelMap): the id's slot count += 1; else the first empty slot; else the weakest slot
// is replaced if it holds a single count (moved to overflow), otherwise overflow += 1. ``sizes``
// (|{j : argmax θ^j = γ}| by id, long enough for every id) follows each voxel's argmax.
void omnimap_observe(int64_t n, const int64_t* rows, const int64_t* instance_ids, int slots, int64_t* slot_ids,
                     int64_t* slot_counts, int64_t* overflow, int64_t* sizes) {
  for (int64_t i = 0; i < n; ++i) {
    const int64_t row = rows[i], id = instance_ids[i];
    int64_t* ids = slot_ids + row * slots;
    int64_t* counts = slot_counts + row * slots;
    const int64_t before = slot_argmax(ids, counts, slots);
    int match = -1, empty = -1, weakest = 0;
    for (int j = 0; j < slots; ++j) {
      if (ids[j] == id) match = j;
      if (ids[j] < 0 && empty < 0) empty = j;
      if (counts[j] < counts[weakest]) weakest = j;
    }
    if (match >= 0) {
      counts[match] += 1;
    } else if (empty >= 0) {
      ids[empty] = id, counts[empty] = 1;
    } else if (counts[weakest] <= 1) {
      overflow[row] += counts[weakest];
      ids[weakest] = id, counts[weakest] = 1;
    } else {
      overflow[row] += 1;
    }
    const int64_t after = slot_argmax(ids, counts, slots);
    if (before >= 0) sizes[before] -= 1;
    if (after >= 0) sizes[after] += 1;
  }
}

}  // extern "C"
