// CPU tile rasterizer for isotropic 3D Gaussians: one pinhole camera per call.
//
// The rendering rule (shared with reference.py, which is the specification):
//   a Gaussian covers pixel p when the Mahalanobis distance q of the pixel centre under its
//   projected (EWA, dilated) covariance is at most 9 (the 3-sigma ellipse) and
//   alpha = min(0.99, opacity * exp(-q / 2)) >= 1/255; pixels composite covering Gaussians
//   front to back by camera depth (ties by index) and stop before the first one that would
//   take the transmittance below 1e-4.
//
// Layout of the work: Gaussians are projected in parallel and only those that can cover a
// pixel are kept (in index order: a view holds a tenth of a room's map, and nothing after
// the projection pays for the rest), sorted once by depth (radix sort) and binned into
// kTile x kTile tiles in that order, so every tile list is already depth sorted.
// Each tile is then composited *Gaussian by Gaussian*: for every splat in the list only the
// tile rows its ellipse reaches are visited, each row as one branch-free vector
// operation, instead of testing every splat at every pixel. Per-pixel state lives in small
// tile-local arrays, so threads (one tile at a time, dynamically scheduled) never share
// writes. The backward pass walks each tile list back to front, recovering the transmittance
// from the forward's final value, writes one gradient record per (Gaussian, tile) entry, and
// a pass over the visible Gaussians sums the records and carries them through the projection.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include "icp_kernel.h"
#include "ssim_kernel.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <type_traits>
#include <vector>

namespace {

// A tile row is one vector of the target's widest registers: 16 floats with AVX-512; 8
// elsewhere, where a 16-lane row would take two registers per value, spill the compositing
// loops' working set to the stack and run several times slower (AVX2).
#if defined(__AVX512F__)
constexpr int kTile = 16;
#else
constexpr int kTile = 8;
#endif
// Footprint bounds (for binning and row ranges) are computed in double from other
// intermediates than the per-pixel test, and must never cut a pixel that the test keeps;
// this slack covers the rounding (rows beyond the ellipse just fail the test).
inline double padded(double extent_px) { return extent_px * (1.0 + 1e-5) + 0.05; }

// Per-Gaussian record after projection.
enum Splat { kU, kV, kConicA, kConicB, kConicC, kOpacity, kDepth, kRed, kGreen, kBlue, kReach,
             kSplatFields };
// Per-entry gradient record: d loss / d(u, v, conic a b c, opacity, rgb, depth); rgb and
// depth in the order of the composited values.
enum Grad { gU, gV, gA, gB, gC, gOpacity, gRed, gGreen, gBlue, gDepth, kGradFields };

template <typename T>
struct Rules {
  static constexpr T kCutoff = T(9);
  static constexpr T kMinAlpha = T(1) / T(255);
  static constexpr T kMaxAlpha = T(0.99);
  static constexpr T kMinTransmittance = T(1e-4);
};

struct Camera {
  double fx, fy, cx, cy;
  int64_t width, height;
  double near, far, eps2d;
  // The Jacobian of the projection is evaluated with x/z, y/z clamped to the image plus a
  // margin of 15% of its size, so Gaussians far outside the view do not blow up in 2D.
  double lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;

  Camera(double fx_, double fy_, double cx_, double cy_, int64_t w, int64_t h, double n,
         double f, double e)
      : fx(fx_), fy(fy_), cx(cx_), cy(cy_), width(w), height(h), near(n), far(f), eps2d(e) {
    lim_x_pos = (w - 0.5 - cx) / fx + 0.15 * w / fx;
    lim_x_neg = (cx + 0.5) / fx + 0.15 * w / fx;
    lim_y_pos = (h - 0.5 - cy) / fy + 0.15 * h / fy;
    lim_y_neg = (cy + 0.5) / fy + 0.15 * h / fy;
  }
  int64_t tiles_x() const { return (width + kTile - 1) / kTile; }
  int64_t tiles_y() const { return (height + kTile - 1) / kTile; }
};

template <typename T>
struct View {
  T r[9];
  T t[3];
  explicit View(const torch::Tensor& viewmat) {
    const T* m = viewmat.data_ptr<T>();
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) r[3 * i + j] = m[4 * i + j];
      t[i] = m[4 * i + 3];
    }
  }
  void apply(const T* p, T* out) const {
    for (int i = 0; i < 3; ++i) out[i] = r[3 * i] * p[0] + r[3 * i + 1] * p[1] + r[3 * i + 2] * p[2] + t[i];
  }
};

// Pixel bounds of one tile, inclusive, clipped to the image.
struct TileBox {
  int x0, x1, y0, y1;
  TileBox(int64_t tile, const Camera& cam) {
    const int64_t tx = tile % cam.tiles_x(), ty = tile / cam.tiles_x();
    x0 = static_cast<int>(tx * kTile);
    y0 = static_cast<int>(ty * kTile);
    x1 = static_cast<int>(std::min<int64_t>(x0 + kTile, cam.width) - 1);
    y1 = static_cast<int>(std::min<int64_t>(y0 + kTile, cam.height) - 1);
  }
};

template <typename T>
inline bool finite3(const T* v) {
  return std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]);
}

// Projects one Gaussian into `splat`; returns false when it cannot cover any pixel. `rect` receives the
// inclusive tile range (x0, x1, y0, y1).
template <typename T>
bool project_gaussian(const T* mean, T scale, const T* rgb, T opacity, const View<T>& view,
                      const Camera& cam, T* splat, int32_t* rect) {
  if (!(opacity >= Rules<T>::kMinAlpha)) return false;
  T p[3];
  view.apply(mean, p);
  // Most of a map is behind the camera or beside the view: those leave at the cheapest test
  // that can tell (a non-finite mean fails the depth test).
  if (!(p[2] > T(cam.near) && p[2] < T(cam.far))) return false;
  const T rz = T(1) / p[2];
  const T xn = p[0] * rz, yn = p[1] * rz;
  const T u = T(cam.fx) * xn + T(cam.cx), v = T(cam.fy) * yn + T(cam.cy);
  if (!std::isfinite(u) || !std::isfinite(v) || !std::isfinite(opacity) || !std::isfinite(scale) ||
      !finite3(rgb))
    return false;
  const T xh = std::min(T(cam.lim_x_pos), std::max(T(-cam.lim_x_neg), xn));
  const T yh = std::min(T(cam.lim_y_pos), std::max(T(-cam.lim_y_neg), yn));
  const T s2 = scale * scale;
  const T gx = T(cam.fx) * rz, gy = T(cam.fy) * rz;
  const T A = s2 * gx * gx * (T(1) + xh * xh) + T(cam.eps2d);
  const T C = s2 * gy * gy * (T(1) + yh * yh) + T(cam.eps2d);
  // The largest footprint (reach 9) first: beside the view, skip the logarithm below.
  const double rx_max = padded(std::sqrt(double(Rules<T>::kCutoff) * double(A)));
  const double ry_max = padded(std::sqrt(double(Rules<T>::kCutoff) * double(C)));
  if (double(u) + rx_max < 0.0 || double(u) - rx_max > double(cam.width - 1) ||
      double(v) + ry_max < 0.0 || double(v) - ry_max > double(cam.height - 1))
    return false;
  const T B = s2 * gx * gy * xh * yh;
  const T det = A * C - B * B;
  if (!(det > T(0)) || !std::isfinite(det)) return false;
  // Beyond q = 2 ln(255 opacity) alpha is below 1/255: low-opacity splats cover less.
  const T reach = std::min(Rules<T>::kCutoff, T(2) * std::log(T(255) * opacity));
  const double rx = padded(std::sqrt(double(reach) * double(A)));
  const double ry = padded(std::sqrt(double(reach) * double(C)));
  const double x0 = std::max(0.0, std::ceil(double(u) - rx));
  const double x1 = std::min(double(cam.width - 1), std::floor(double(u) + rx));
  const double y0 = std::max(0.0, std::ceil(double(v) - ry));
  const double y1 = std::min(double(cam.height - 1), std::floor(double(v) + ry));
  if (x0 > x1 || y0 > y1) return false;
  const T inv = T(1) / det;
  splat[kU] = u;
  splat[kV] = v;
  splat[kConicA] = C * inv;
  splat[kConicB] = -B * inv;
  splat[kConicC] = A * inv;
  splat[kOpacity] = opacity;
  splat[kDepth] = p[2];
  splat[kRed] = rgb[0];
  splat[kGreen] = rgb[1];
  splat[kBlue] = rgb[2];
  splat[kReach] = reach;
  rect[0] = static_cast<int32_t>(x0) / kTile;
  rect[1] = static_cast<int32_t>(x1) / kTile;
  rect[2] = static_cast<int32_t>(y0) / kTile;
  rect[3] = static_cast<int32_t>(y1) / kTile;
  return true;
}

// One tile row as a kTile-lane vector (GCC/Clang vector extensions: AVX-512, AVX2 or SSE code
// as the target allows), with the matching integer mask type; comparisons give -1 / 0 lanes.
template <typename T>
struct Row;
template <>
struct Row<float> {
  typedef float V __attribute__((vector_size(kTile * sizeof(float))));
  typedef int32_t I __attribute__((vector_size(kTile * sizeof(float))));
  static constexpr float kRoundMagic = 12582912.0f;  // 1.5 * 2^23
  static constexpr int kMantissa = 23, kBias = 127;
  static constexpr float kLog2e = 1.44269504f, kLn2Hi = 0.693359375f, kLn2Lo = -2.12194440e-4f;
  static constexpr int kDegree = 7;
};
template <>
struct Row<double> {
  typedef double V __attribute__((vector_size(kTile * sizeof(double))));
  typedef int64_t I __attribute__((vector_size(kTile * sizeof(double))));
  static constexpr double kRoundMagic = 6755399441055744.0;  // 1.5 * 2^52
  static constexpr int kMantissa = 52, kBias = 1023;
  static constexpr double kLog2e = 1.4426950408889634, kLn2Hi = 6.93145751953125e-1,
                          kLn2Lo = 1.42860682030941723212e-6;
  static constexpr int kDegree = 12;
};
static_assert(sizeof(Row<float>::V) == kTile * sizeof(float), "a row vector spans one tile row");
static_assert(sizeof(Row<double>::V) == kTile * sizeof(double), "a row vector spans one tile row");

template <typename T>
inline typename Row<T>::V broadcast(T value) {
  return typename Row<T>::V{} + value;
}

template <typename T>
inline typename Row<T>::I broadcast_int(int64_t value) {
  return typename Row<T>::I{} + static_cast<decltype(typename Row<T>::I{}[0])>(value);
}

// Sum of the lanes by halving (a few shuffles, not one extract per lane: this runs once per
// splat and tile, often for only a handful of rows).
template <typename T, int N>
inline T lane_sum(const void* lanes) {
  if constexpr (N == 2) {
    const T* v = static_cast<const T*>(lanes);
    return v[0] + v[1];
  } else {
    typedef T Half __attribute__((vector_size(N / 2 * sizeof(T))));
    Half lo, hi;
    std::memcpy(&lo, lanes, sizeof(Half));
    std::memcpy(&hi, static_cast<const char*>(lanes) + sizeof(Half), sizeof(Half));
    const Half sum = lo + hi;
    return lane_sum<T, N / 2>(&sum);
  }
}

// Whether any lane of a mask is set, 64 bits at a time.
template <typename T>
inline bool any_lane(const typename Row<T>::I& mask) {
  uint64_t words[sizeof(mask) / 8];
  std::memcpy(words, &mask, sizeof(mask));
  uint64_t any = 0;
  for (uint64_t word : words) any |= word;
  return any != 0;
}

// e^x lane-wise for -30 <= x <= 0 from basic arithmetic (Cody-Waite reduction, Taylor
// polynomial, exponent bits): vectorised, and bit-identical wherever it is evaluated, so the
// backward pass sees exactly the forward's coverage. Relative error ~1e-7 (float), ~1e-15
// (double). Smaller x are clamped to -30: only q <= 9 (x >= -4.5) is ever used, and lanes far
// from a splat would otherwise yield denormals, which cost ~100 cycles per operation.
template <typename T>
inline typename Row<T>::V exp_nonpositive(typename Row<T>::V x) {
  using R = Row<T>;
  using V = typename R::V;
  using I = typename R::I;
  x = x > T(-30) ? x : broadcast<T>(T(-30));
  const V n = (x * R::kLog2e + R::kRoundMagic) - R::kRoundMagic;  // round to nearest
  const V r = (x - n * R::kLn2Hi) - n * R::kLn2Lo;
  T inv_factorial[R::kDegree + 1];
  inv_factorial[0] = T(1);
  for (int k = 1; k <= R::kDegree; ++k) inv_factorial[k] = inv_factorial[k - 1] / T(k);
  // Estrin's scheme, not Horner's: the same polynomial in a dependency chain of log2(degree)
  // steps instead of degree steps. The compositing loops are bound by this chain's latency.
  V terms[R::kDegree + 1];
  for (int k = 0; k <= R::kDegree; ++k) terms[k] = broadcast<T>(inv_factorial[k]);
  V power = r;
  for (int count = R::kDegree + 1; count > 1; count = (count + 1) / 2) {
    for (int i = 0; i < count / 2; ++i) terms[i] = terms[2 * i] + terms[2 * i + 1] * power;
    if (count % 2) terms[count / 2] = terms[count - 1];
    power = power * power;
  }
  const V p = terms[0];
  const I bits = (__builtin_convertvector(n, I) + R::kBias) << R::kMantissa;
  return p * (V)bits;  // a same-size vector cast reinterprets the bits
}

// Inclusive rows of `box` that the splat's footprint q <= reach may reach.
template <typename T>
inline std::pair<int, int> covered_rows(const T* s, const TileBox& box) {
  const double a = s[kConicA], b = s[kConicB], c = s[kConicC];
  const double ry = padded(std::sqrt(double(s[kReach]) * a / (a * c - b * b)));
  const double v = s[kV];
  return {static_cast<int>(std::max<double>(box.y0, std::ceil(v - ry))),
          static_cast<int>(std::min<double>(box.y1, std::floor(v + ry)))};
}

// The one coverage test both passes share, for a row of pixels at offsets (dx, dy) from the
// splat's centre: the covered-lane mask, alpha, and exp(-q/2) in `gauss`.
template <typename T>
inline typename Row<T>::I splat_alpha(const T* s, const typename Row<T>::V& dx, T dy,
                                      typename Row<T>::V& gauss, typename Row<T>::V& alpha) {
  using V = typename Row<T>::V;
  const V q = s[kConicA] * dx * dx + (T(2) * s[kConicB] * dy) * dx + s[kConicC] * dy * dy;
  gauss = exp_nonpositive<T>(T(-0.5) * q);
  const V raw = s[kOpacity] * gauss;
  alpha = raw < Rules<T>::kMaxAlpha ? raw : broadcast<T>(Rules<T>::kMaxAlpha);
  return (q <= Rules<T>::kCutoff) & (alpha >= Rules<T>::kMinAlpha);
}

// splat_alpha for rows y0..y1 of a tile (index y - row0), in a pass of its own: the rows are
// independent, so their exponentials overlap in the pipeline, where interleaved with the
// compositing each row would wait for the one before.
template <typename T>
struct RowCoverage {
  typename Row<T>::V gauss[kTile], alpha[kTile];
  typename Row<T>::I covers[kTile];

  void compute(const T* s, const typename Row<T>::V& dx, int y0, int y1, int row0) {
    for (int y = y0; y <= y1; ++y) {
      const int r = y - row0;
      covers[r] = splat_alpha(s, dx, T(y) - s[kV], gauss[r], alpha[r]);
    }
  }
};

// Runs f(tile) for every tile, threads taking the next tile as they finish one: tile costs
// vary a lot (walls vs. ceiling), so a static split would leave a core idle.
template <typename F>
void parallel_over(int64_t count, F&& f) {
  std::atomic<int64_t> next{0};
  const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), count));
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    for (int64_t i; (i = next.fetch_add(1, std::memory_order_relaxed)) < count;) f(i);
  });
}

// Stable LSD radix sort of `ids` by the positive floating-point `keys` (whose bit patterns
// order like the values).
template <typename T>
void sort_by_depth(std::vector<T>& keys, std::vector<int32_t>& ids) {
  using Bits = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  const size_t n = keys.size();
  std::vector<Bits> bits(n), bits_tmp(n);
  std::vector<int32_t> ids_tmp(n);
  for (size_t i = 0; i < n; ++i) std::memcpy(&bits[i], &keys[i], sizeof(T));
  for (unsigned shift = 0; shift < 8 * sizeof(Bits); shift += 8) {
    std::array<size_t, 257> count{};
    for (size_t i = 0; i < n; ++i) ++count[((bits[i] >> shift) & 0xFF) + 1];
    if (std::any_of(count.begin() + 1, count.end(), [n](size_t c) { return c == n; })) continue;
    for (int d = 0; d < 256; ++d) count[d + 1] += count[d];
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(bits[i] >> shift) & 0xFF]++;
      bits_tmp[dst] = bits[i];
      ids_tmp[dst] = ids[i];
    }
    bits.swap(bits_tmp);
    ids.swap(ids_tmp);
  }
}

struct Binning {
  torch::Tensor tile_offsets;   // (tiles + 1) int64: tile t's splats are tile_ids[offsets[t]..]
  torch::Tensor tile_ids;       // (entries) int32 splat indices, depth ordered per tile
  torch::Tensor entry_offsets;  // (visible + 1) int64: splat g's entries, in entry_pos
  torch::Tensor entry_pos;      // (entries) int64: where each entry of g sits in tile_ids
};

template <typename T>
Binning bin_splats(const T* splats, const int32_t* rects, int64_t n, const Camera& cam,
                   bool with_entries) {
  const int64_t tiles_x = cam.tiles_x(), tiles = tiles_x * cam.tiles_y();
  std::vector<T> depths(n);
  std::vector<int32_t> order(n);
  for (int64_t i = 0; i < n; ++i) {
    depths[i] = splats[i * kSplatFields + kDepth];
    order[i] = static_cast<int32_t>(i);
  }
  sort_by_depth(depths, order);

  Binning bins;
  bins.tile_offsets = torch::zeros({tiles + 1}, torch::kInt64);
  int64_t* offsets = bins.tile_offsets.data_ptr<int64_t>();
  for (int32_t g : order) {
    const int32_t* r = rects + 4 * g;
    for (int32_t ty = r[2]; ty <= r[3]; ++ty)
      for (int32_t tx = r[0]; tx <= r[1]; ++tx) ++offsets[ty * tiles_x + tx + 1];
  }
  for (int64_t t = 0; t < tiles; ++t) offsets[t + 1] += offsets[t];
  const int64_t entries = offsets[tiles];
  bins.tile_ids = torch::empty({entries}, torch::kInt32);
  int32_t* ids = bins.tile_ids.data_ptr<int32_t>();
  int64_t* entry_offsets = nullptr;
  int64_t* entry_pos = nullptr;
  if (with_entries) {
    bins.entry_offsets = torch::zeros({n + 1}, torch::kInt64);
    bins.entry_pos = torch::empty({entries}, torch::kInt64);
    entry_offsets = bins.entry_offsets.data_ptr<int64_t>();
    entry_pos = bins.entry_pos.data_ptr<int64_t>();
    for (int64_t g = 0; g < n; ++g) {
      const int32_t* r = rects + 4 * g;
      const int64_t count = int64_t(r[1] - r[0] + 1) * (r[3] - r[2] + 1);
      entry_offsets[g + 1] = entry_offsets[g] + count;
    }
  }
  std::vector<int64_t> cursor(offsets, offsets + tiles);
  for (int32_t g : order) {
    const int32_t* r = rects + 4 * g;
    int64_t j = with_entries ? entry_offsets[g] : 0;
    for (int32_t ty = r[2]; ty <= r[3]; ++ty) {
      for (int32_t tx = r[0]; tx <= r[1]; ++tx) {
        const int64_t pos = cursor[ty * tiles_x + tx]++;
        ids[pos] = g;
        if (with_entries) entry_pos[j++] = pos;
      }
    }
  }
  return bins;
}

// Tile-local per-pixel state is one row vector per tile row, lane = x - tile x0; lanes right
// of the image start finished (forward) or with no contributor (backward), so they never count.
template <typename T>
void composite_tile(int64_t tile, const Camera& cam, const T* splats, const int64_t* offsets,
                    const int32_t* ids, T* color, T* depth, T* silhouette, T* final_t,
                    int32_t* last) {
  using V = typename Row<T>::V;
  using I = typename Row<T>::I;
  const TileBox box(tile, cam);
  const int width = box.x1 - box.x0 + 1, rows = box.y1 - box.y0 + 1;
  V lane_x;
  I outside;
  for (int lane = 0; lane < kTile; ++lane) {
    lane_x[lane] = T(box.x0 + lane);
    outside[lane] = lane >= width ? -1 : 0;
  }
  V trans[kTile], acc_r[kTile], acc_g[kTile], acc_b[kTile], acc_d[kTile];
  I last_local[kTile], done[kTile];
  for (int r = 0; r < kTile; ++r) {
    trans[r] = broadcast<T>(T(1));
    acc_r[r] = acc_g[r] = acc_b[r] = acc_d[r] = V{};
    last_local[r] = broadcast_int<T>(-1);
    done[r] = outside;
  }
  int64_t open = int64_t(width) * rows;

  RowCoverage<T> coverage;
  const int64_t begin = offsets[tile], end = offsets[tile + 1];
  for (int64_t k = begin; k < end && open > 0; ++k) {
    const T* s = splats + int64_t(ids[k]) * kSplatFields;
    const I index = broadcast_int<T>(k - begin);
    const T red = s[kRed], green = s[kGreen], blue = s[kBlue], z = s[kDepth];
    const V dx = lane_x - s[kU];
    const auto [y0, y1] = covered_rows(s, box);
    coverage.compute(s, dx, y0, y1, box.y0);
    I stopped{};
    for (int y = y0; y <= y1; ++y) {
      const int r = y - box.y0;
      const I covers = coverage.covers[r] & ~done[r];
      const V a = covers ? coverage.alpha[r] : V{};
      const V next = trans[r] * (T(1) - a);
      const I stop = covers & (next < Rules<T>::kMinTransmittance);
      const I take = covers & ~stop;
      const V w = take ? a * trans[r] : V{};
      acc_r[r] += w * red;
      acc_g[r] += w * green;
      acc_b[r] += w * blue;
      acc_d[r] += w * z;
      trans[r] = take ? next : trans[r];
      last_local[r] = take ? index : last_local[r];
      done[r] |= stop;
      stopped |= stop;
    }
    if (any_lane<T>(stopped)) {
      open = 0;
      for (int r = 0; r < rows; ++r)
        for (int lane = 0; lane < kTile; ++lane) open += done[r][lane] == 0;
    }
  }
  for (int y = box.y0; y <= box.y1; ++y) {
    const int r = y - box.y0;
    for (int x = box.x0; x <= box.x1; ++x) {
      const int lane = x - box.x0;
      const int64_t pix = int64_t(y) * cam.width + x;
      color[3 * pix] = acc_r[r][lane];
      color[3 * pix + 1] = acc_g[r][lane];
      color[3 * pix + 2] = acc_b[r][lane];
      depth[pix] = acc_d[r][lane];
      silhouette[pix] = T(1) - trans[r][lane];
      if (final_t) {
        final_t[pix] = trans[r][lane];
        last[pix] = static_cast<int32_t>(last_local[r][lane]);
      }
    }
  }
}

template <typename T>
void composite_tile_backward(int64_t tile, const Camera& cam, const T* splats,
                             const int64_t* offsets, const int32_t* ids, const T* final_t,
                             const int32_t* last, const T* grad_color, const T* grad_depth,
                             const T* grad_sil, T* entry_grads) {
  using V = typename Row<T>::V;
  using I = typename Row<T>::I;
  const TileBox box(tile, cam);
  // Per pixel: running transmittance, the blend of what lies behind the current splat
  // (rgb, depth), incoming gradients (rgb, depth, silhouette), final transmittance and the
  // last contributor.
  V lane_x;
  for (int lane = 0; lane < kTile; ++lane) lane_x[lane] = T(box.x0 + lane);
  V trans[kTile], t_end[kTile], behind[4][kTile], upstream[5][kTile];
  I last_local[kTile];
  for (int r = 0; r < kTile; ++r) {
    trans[r] = t_end[r] = broadcast<T>(T(1));
    last_local[r] = broadcast_int<T>(-1);
    for (auto& plane : behind) plane[r] = V{};
    for (auto& plane : upstream) plane[r] = V{};
  }
  for (int y = box.y0; y <= box.y1; ++y) {
    const int r = y - box.y0;
    for (int x = box.x0; x <= box.x1; ++x) {
      const int lane = x - box.x0;
      const int64_t pix = int64_t(y) * cam.width + x;
      trans[r][lane] = t_end[r][lane] = final_t[pix];
      last_local[r][lane] = last[pix];
      for (int c = 0; c < 3; ++c) upstream[c][r][lane] = grad_color[3 * pix + c];
      upstream[3][r][lane] = grad_depth[pix];
      upstream[4][r][lane] = grad_sil[pix];
    }
  }

  RowCoverage<T> coverage;
  const int64_t begin = offsets[tile], end = offsets[tile + 1];
  for (int64_t k = end - 1; k >= begin; --k) {
    const T* s = splats + int64_t(ids[k]) * kSplatFields;
    const I index = broadcast_int<T>(k - begin);
    const T ca = s[kConicA], cb = s[kConicB], cc = s[kConicC], opacity = s[kOpacity];
    const T values[4] = {s[kRed], s[kGreen], s[kBlue], s[kDepth]};
    const V dx = lane_x - s[kU];
    V g[kGradFields] = {};
    const auto [y0, y1] = covered_rows(s, box);
    coverage.compute(s, dx, y0, y1, box.y0);
    for (int y = y0; y <= y1; ++y) {
      const int r = y - box.y0;
      const T dy = T(y) - s[kV];
      const V gauss = coverage.gauss[r];
      const I covers = coverage.covers[r] & (index <= last_local[r]);
      const V a = covers ? coverage.alpha[r] : V{};
      const V inv_keep = T(1) / (T(1) - a);
      const V t_before = trans[r] * inv_keep;
      const V w = a * t_before;
      V d_alpha = upstream[4][r] * t_end[r] * inv_keep;
      for (int c = 0; c < 4; ++c) {
        g[gRed + c] += upstream[c][r] * w;
        d_alpha += upstream[c][r] * (values[c] * t_before - behind[c][r] * inv_keep);
        behind[c][r] += values[c] * w;
      }
      trans[r] = t_before;
      // Where alpha is clamped at its maximum it no longer depends on opacity or position.
      const I free = covers & (opacity * gauss < Rules<T>::kMaxAlpha);
      const V d_gauss = free ? d_alpha : V{};
      const V d_q = T(-0.5) * a * d_gauss;
      g[gOpacity] += d_gauss * gauss;
      g[gU] += d_q * T(-2) * (ca * dx + cb * dy);
      g[gV] += d_q * T(-2) * (cb * dx + cc * dy);
      g[gA] += d_q * dx * dx;
      g[gB] += d_q * T(2) * dx * dy;
      g[gC] += d_q * dy * dy;
    }
    T* record = entry_grads + k * kGradFields;
    for (int f = 0; f < kGradFields; ++f) record[f] = lane_sum<T, kTile>(&g[f]);
  }
}

Camera make_camera(double fx, double fy, double cx, double cy, int64_t width, int64_t height,
                   double near, double far, double eps2d) {
  TORCH_CHECK(width > 0 && height > 0, "image size must be positive, got ", width, "x", height);
  TORCH_CHECK(fx > 0 && fy > 0, "focal lengths must be positive");
  TORCH_CHECK(near > 0 && far > near, "need 0 < near < far");
  TORCH_CHECK(eps2d > 0, "eps2d must be positive (it keeps the 2D covariance invertible)");
  return Camera(fx, fy, cx, cy, width, height, near, far, eps2d);
}

void check_inputs(const torch::Tensor& means, const torch::Tensor& scales,
                  const torch::Tensor& colors, const torch::Tensor& opacities,
                  const torch::Tensor& mask, const torch::Tensor& viewmat) {
  const auto dtype = means.scalar_type();
  TORCH_CHECK(dtype == torch::kFloat32 || dtype == torch::kFloat64,
              "means must be float32 or float64");
  const int64_t n = means.size(0);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must be (N, 3)");
  TORCH_CHECK(scales.dim() == 1 && scales.size(0) == n, "scales must be (N,)");
  TORCH_CHECK(colors.dim() == 2 && colors.size(0) == n && colors.size(1) == 3, "colors must be (N, 3)");
  TORCH_CHECK(opacities.dim() == 1 && opacities.size(0) == n, "opacities must be (N,)");
  TORCH_CHECK(viewmat.dim() == 2 && viewmat.size(0) == 3 && viewmat.size(1) == 4, "viewmat must be (3, 4)");
  TORCH_CHECK(mask.numel() == 0 || (mask.dim() == 1 && mask.size(0) == n && mask.scalar_type() == torch::kBool),
              "mask must be empty or a (N,) bool tensor");
  for (const auto* t : {&means, &scales, &colors, &opacities, &viewmat}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->scalar_type() == dtype,
                "inputs must be contiguous CPU tensors of one dtype");
  }
  TORCH_CHECK(mask.numel() == 0 || (mask.device().is_cpu() && mask.is_contiguous()), "mask must be a contiguous CPU tensor");
  TORCH_CHECK(n < (int64_t(1) << 31), "too many Gaussians for int32 indices");
}

template <typename T>
std::vector<torch::Tensor> forward_impl(const torch::Tensor& means, const torch::Tensor& scales,
                                        const torch::Tensor& colors, const torch::Tensor& opacities,
                                        const torch::Tensor& mask, const torch::Tensor& viewmat,
                                        const Camera& cam, bool for_backward) {
  const int64_t n = means.size(0);
  const auto opts = means.options();
  const View<T> view(viewmat);
  // Only the visible Gaussians (often a tenth of the map) go on: every later pass, forward
  // and backward, is over them alone. Each chunk of the parallel projection keeps its own
  // list, and the lists are joined in index order, so splat order (the tie rule) does not
  // depend on the thread count.
  struct Chunk {
    int64_t begin;
    std::vector<T> splats;
    std::vector<int32_t> rects, ids;
  };
  std::vector<Chunk> chunks;
  std::mutex chunks_lock;
  const T* m = means.data_ptr<T>();
  const T* sc = scales.data_ptr<T>();
  const T* col = colors.data_ptr<T>();
  const T* op = opacities.data_ptr<T>();
  const bool* keep = mask.numel() ? mask.data_ptr<bool>() : nullptr;
  at::parallel_for(0, n, 4096, [&](int64_t b, int64_t e) {
    Chunk chunk{b, {}, {}, {}};
    // A view holds a fraction of the map; reserve for a quarter and let the rare rest grow.
    const size_t expected = static_cast<size_t>((e - b) / 4 + 16);
    chunk.splats.reserve(expected * kSplatFields);
    chunk.rects.reserve(expected * 4);
    chunk.ids.reserve(expected);
    T splat[kSplatFields];
    int32_t rect[4];
    for (int64_t i = b; i < e; ++i) {
      if ((keep && !keep[i]) ||
          !project_gaussian(m + 3 * i, sc[i], col + 3 * i, op[i], view, cam, splat, rect))
        continue;
      chunk.splats.insert(chunk.splats.end(), splat, splat + kSplatFields);
      chunk.rects.insert(chunk.rects.end(), rect, rect + 4);
      chunk.ids.push_back(static_cast<int32_t>(i));
    }
    const std::lock_guard<std::mutex> guard(chunks_lock);
    chunks.push_back(std::move(chunk));
  });
  std::sort(chunks.begin(), chunks.end(),
            [](const Chunk& a, const Chunk& b) { return a.begin < b.begin; });
  int64_t visible = 0;
  for (const Chunk& chunk : chunks) visible += static_cast<int64_t>(chunk.ids.size());
  torch::Tensor splats = torch::empty({visible, kSplatFields}, opts);
  torch::Tensor splat_ids = torch::empty({visible}, torch::kInt32);
  std::vector<int32_t> rects(4 * visible);
  T* sp = splats.data_ptr<T>();
  int32_t* sid = splat_ids.data_ptr<int32_t>();
  int64_t at = 0;
  for (const Chunk& chunk : chunks) {
    std::copy(chunk.splats.begin(), chunk.splats.end(), sp + at * kSplatFields);
    std::copy(chunk.rects.begin(), chunk.rects.end(), rects.begin() + 4 * at);
    std::copy(chunk.ids.begin(), chunk.ids.end(), sid + at);
    at += static_cast<int64_t>(chunk.ids.size());
  }
  Binning bins = bin_splats(sp, rects.data(), visible, cam, for_backward);

  const int64_t h = cam.height, w = cam.width;
  torch::Tensor color = torch::empty({h, w, 3}, opts);
  torch::Tensor depth = torch::empty({h, w}, opts);
  torch::Tensor silhouette = torch::empty({h, w}, opts);
  torch::Tensor final_t, last;
  if (for_backward) {
    final_t = torch::empty({h, w}, opts);
    last = torch::empty({h, w}, torch::kInt32);
  }
  const int64_t* offsets = bins.tile_offsets.data_ptr<int64_t>();
  const int32_t* ids = bins.tile_ids.data_ptr<int32_t>();
  T* out_c = color.data_ptr<T>();
  T* out_d = depth.data_ptr<T>();
  T* out_s = silhouette.data_ptr<T>();
  T* out_t = for_backward ? final_t.data_ptr<T>() : nullptr;
  int32_t* out_l = for_backward ? last.data_ptr<int32_t>() : nullptr;
  parallel_over(cam.tiles_x() * cam.tiles_y(), [&](int64_t tile) {
    composite_tile(tile, cam, static_cast<const T*>(sp), offsets, ids, out_c, out_d, out_s, out_t, out_l);
  });
  if (!for_backward) return {color, depth, silhouette};
  return {color, depth, silhouette, splats, splat_ids, bins.tile_offsets, bins.tile_ids,
          bins.entry_offsets, bins.entry_pos, final_t, last};
}

template <typename T>
std::vector<torch::Tensor> backward_impl(const torch::Tensor& means, const torch::Tensor& scales,
                                         const torch::Tensor& viewmat, const Camera& cam,
                                         const torch::Tensor& splats, const torch::Tensor& splat_ids,
                                         const torch::Tensor& tile_offsets,
                                         const torch::Tensor& tile_ids, const torch::Tensor& entry_offsets,
                                         const torch::Tensor& entry_pos, const torch::Tensor& final_t,
                                         const torch::Tensor& last, const torch::Tensor& grad_color,
                                         const torch::Tensor& grad_depth, const torch::Tensor& grad_sil) {
  const int64_t n = means.size(0);
  const auto opts = means.options();
  const T* sp = splats.data_ptr<T>();
  const int64_t* offsets = tile_offsets.data_ptr<int64_t>();
  const int32_t* ids = tile_ids.data_ptr<int32_t>();
  torch::Tensor entry_grads = torch::empty({tile_ids.numel(), kGradFields}, opts);
  T* eg = entry_grads.data_ptr<T>();
  const T* ft = final_t.data_ptr<T>();
  const int32_t* ls = last.data_ptr<int32_t>();
  const T* gc = grad_color.data_ptr<T>();
  const T* gd = grad_depth.data_ptr<T>();
  const T* gs = grad_sil.data_ptr<T>();
  parallel_over(cam.tiles_x() * cam.tiles_y(), [&](int64_t tile) {
    composite_tile_backward(tile, cam, sp, offsets, ids, ft, ls, gc, gd, gs, eg);
  });

  torch::Tensor grad_means = torch::zeros({n, 3}, opts);
  torch::Tensor grad_scales = torch::zeros({n}, opts);
  torch::Tensor grad_colors = torch::zeros({n, 3}, opts);
  torch::Tensor grad_opacities = torch::zeros({n}, opts);
  T* gm = grad_means.data_ptr<T>();
  T* gsc = grad_scales.data_ptr<T>();
  T* gcol = grad_colors.data_ptr<T>();
  T* gop = grad_opacities.data_ptr<T>();
  const T* m = means.data_ptr<T>();
  const T* sc = scales.data_ptr<T>();
  const int64_t* eo = entry_offsets.data_ptr<int64_t>();
  const int64_t* ep = entry_pos.data_ptr<int64_t>();
  const View<T> view(viewmat);
  const int32_t* sid = splat_ids.data_ptr<int32_t>();
  std::vector<std::array<double, 12>> view_grads(at::get_num_threads(), std::array<double, 12>{});

  at::parallel_for(0, splat_ids.numel(), 1024, [&](int64_t b, int64_t e) {
    std::array<double, 12>& vg = view_grads[at::get_thread_num()];
    for (int64_t c = b; c < e; ++c) {
      T g[kGradFields] = {};
      for (int64_t j = eo[c]; j < eo[c + 1]; ++j) {
        const T* rec = eg + ep[j] * kGradFields;
        for (int f = 0; f < kGradFields; ++f) g[f] += rec[f];
      }
      const T* splat = sp + c * kSplatFields;
      const int64_t i = sid[c];
      gcol[3 * i] = g[gRed];
      gcol[3 * i + 1] = g[gGreen];
      gcol[3 * i + 2] = g[gBlue];
      gop[i] = g[gOpacity];

      // Through the inverse: d conic -> d covariance (the off-diagonal b appears twice in q).
      const T ca = splat[kConicA], cb = splat[kConicB], cc = splat[kConicC];
      const T dA = -(ca * ca * g[gA] + ca * cb * g[gB] + cb * cb * g[gC]);
      const T dC = -(cb * cb * g[gA] + cb * cc * g[gB] + cc * cc * g[gC]);
      const T dB = T(-2) * (ca * cb * g[gA] + T(0.5) * (ca * cc + cb * cb) * g[gB] + cb * cc * g[gC]);

      // Through the EWA covariance s^2 J J^T + eps2d I and the pinhole projection.
      T p[3];
      view.apply(m + 3 * i, p);
      const T rz = T(1) / p[2];
      const T xn = p[0] * rz, yn = p[1] * rz;
      const bool x_free = xn >= T(-cam.lim_x_neg) && xn <= T(cam.lim_x_pos);
      const bool y_free = yn >= T(-cam.lim_y_neg) && yn <= T(cam.lim_y_pos);
      const T xh = std::min(T(cam.lim_x_pos), std::max(T(-cam.lim_x_neg), xn));
      const T yh = std::min(T(cam.lim_y_pos), std::max(T(-cam.lim_y_neg), yn));
      const T fx = T(cam.fx), fy = T(cam.fy);
      const T rz2 = rz * rz;
      const T s = sc[i], s2 = s * s;
      const T kA = fx * fx * (T(1) + xh * xh) * rz2;
      const T kB = fx * fy * xh * yh * rz2;
      const T kC = fy * fy * (T(1) + yh * yh) * rz2;
      const T d_s2 = dA * kA + dB * kB + dC * kC;
      const T d_xh = s2 * rz2 * (dA * fx * fx * T(2) * xh + dB * fx * fy * yh);
      const T d_yh = s2 * rz2 * (dC * fy * fy * T(2) * yh + dB * fx * fy * xh);
      T d_cam[3];
      d_cam[0] = g[gU] * fx * rz + (x_free ? d_xh * rz : T(0));
      d_cam[1] = g[gV] * fy * rz + (y_free ? d_yh * rz : T(0));
      d_cam[2] = g[gDepth] - (g[gU] * fx * xn + g[gV] * fy * yn) * rz - T(2) * rz * s2 * d_s2 -
                 (x_free ? d_xh * xn * rz : T(0)) - (y_free ? d_yh * yn * rz : T(0));
      gsc[i] = T(2) * s * d_s2;
      for (int j = 0; j < 3; ++j) {
        gm[3 * i + j] = view.r[j] * d_cam[0] + view.r[3 + j] * d_cam[1] + view.r[6 + j] * d_cam[2];
        for (int k = 0; k < 3; ++k) vg[4 * j + k] += double(d_cam[j]) * double(m[3 * i + k]);
        vg[4 * j + 3] += double(d_cam[j]);
      }
    }
  });
  torch::Tensor grad_view = torch::zeros({3, 4}, torch::kFloat64);
  double* gv = grad_view.data_ptr<double>();
  for (const auto& vg : view_grads)
    for (int k = 0; k < 12; ++k) gv[k] += vg[k];
  return {grad_means, grad_scales, grad_colors, grad_opacities, grad_view.to(means.scalar_type())};
}

std::vector<torch::Tensor> forward(const torch::Tensor& means, const torch::Tensor& scales,
                                   const torch::Tensor& colors, const torch::Tensor& opacities,
                                   const torch::Tensor& mask, const torch::Tensor& viewmat,
                                   double fx, double fy, double cx, double cy, int64_t width,
                                   int64_t height, double near, double far, double eps2d,
                                   bool for_backward) {
  check_inputs(means, scales, colors, opacities, mask, viewmat);
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, near, far, eps2d);
  return AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_forward", [&] {
    return forward_impl<scalar_t>(means, scales, colors, opacities, mask, viewmat, cam, for_backward);
  });
}

std::vector<torch::Tensor> backward(const torch::Tensor& means, const torch::Tensor& scales,
                                    const torch::Tensor& viewmat, double fx, double fy, double cx,
                                    double cy, int64_t width, int64_t height, double near,
                                    double far, double eps2d, const torch::Tensor& splats,
                                    const torch::Tensor& splat_ids, const torch::Tensor& tile_offsets, const torch::Tensor& tile_ids,
                                    const torch::Tensor& entry_offsets, const torch::Tensor& entry_pos,
                                    const torch::Tensor& final_t, const torch::Tensor& last,
                                    const torch::Tensor& grad_color, const torch::Tensor& grad_depth,
                                    const torch::Tensor& grad_sil) {
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, near, far, eps2d);
  for (const auto* t : {&grad_color, &grad_depth, &grad_sil}) {
    TORCH_CHECK(t->is_contiguous() && t->scalar_type() == means.scalar_type() && t->device().is_cpu(),
                "output gradients must be contiguous CPU tensors of the input dtype");
  }
  TORCH_CHECK(grad_color.numel() == height * width * 3 && grad_depth.numel() == height * width &&
              grad_sil.numel() == height * width, "output gradients do not match the image size");
  return AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_backward", [&] {
    return backward_impl<scalar_t>(means, scales, viewmat, cam, splats, splat_ids, tile_offsets, tile_ids,
                                   entry_offsets, entry_pos, final_t, last, grad_color, grad_depth,
                                   grad_sil);
  });
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "CPU tile rasterizer for isotropic 3D Gaussians (see cpu_backend.py)";
  m.def("forward", &forward, py::call_guard<py::gil_scoped_release>(),
        "Render one camera: [color, depth, silhouette] (+ the state backward needs)");
  m.def("backward", &backward, py::call_guard<py::gil_scoped_release>(),
        "Gradients [means, scales, colors, opacities, viewmat] of one camera's render");
  m.def("mean_ssim", &ssim_kernel::mean_ssim, py::call_guard<py::gil_scoped_release>(),
        "[mean SSIM] (+ its gradient with respect to the first image) of two (H, W, C) images");
  m.def("icp_normal_equations", &icp_kernel::normal_equations, py::call_guard<py::gil_scoped_release>(),
        "[H (36), g (6), chi2, depth cost, photometric cost, pairs] of one camera against one reference");
  m.attr("TILE_SIZE") = kTile;
}
