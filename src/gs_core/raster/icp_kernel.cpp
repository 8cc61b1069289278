// The geometric tracker's normal equations for one (camera, reference) pair in one pass.
//
// The rule is geometric_tracking.GeometricTracker._normal_equations (the specification, and
// the path on other devices): each valid current pixel is moved into the reference camera,
// associated with the reference's points and normals at its projection (bilinear, or the
// nearest pixel), gated (inside the image, a valid reference, normals within the angle, the
// pair within the distance, the residual within the outlier sigmas), and adds
// w J^T J and w r J to the 6x6 system, with the Huber weight over the depth noise of both ends.
// The grey-level term, on the same pairs, adds its own.
//
// Why a kernel: through torch each iteration makes some forty full-length temporaries per
// camera and reference (the bilinear gathers, the projections, the masks), about 0.17 s per
// Gauss-Newton iteration of a 320x240 rig frame with four references on one core; here every
// pair is finished in registers and only the 6x6 sums are kept.
//
// Geometry and gating are computed in double: the torch path computes them in the images'
// float32, so a pair exactly at a gate's threshold may be decided differently; the systems
// agree to float32's precision otherwise (tests/test_geometric_tracking.py).
#include "icp_kernel.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <mutex>
#include <utility>
#include <vector>

namespace icp_kernel {
namespace {

// [H (6x6, only the upper triangle accumulated), g (6), chi2, depth cost, photometric cost, pairs]
constexpr int kH = 0, kG = 36, kChi2 = 42, kCost = 43, kCostPhoto = 44, kPairs = 45, kSize = 46;
using Sums = std::array<double, kSize>;

struct Settings {
  double cos_max_angle, max_distance, outlier_sigmas, huber, sigma_a, sigma_b;
  bool symmetric;
  double photometric_sigma, min_gradient;
  bool bilinear;
};

inline double huber_cost(double scaled, double k) {
  const double a = std::fabs(scaled);
  return a <= k ? 0.5 * a * a : k * (a - 0.5 * k);
}

inline double huber_weight(double scaled, double k) {
  return std::min(k / std::max(std::fabs(scaled), 1e-12), 1.0);
}

// Bilinear sample of C channels of an (H, W, C) image at (u, v), clamped as _bilinear clamps.
template <int C>
inline void bilinear(const float* image, int H, int W, double u, double v, double* out) {
  u = std::min(std::max(u, 0.0), W - 1.001);
  v = std::min(std::max(v, 0.0), H - 1.001);
  const double u0 = std::floor(u), v0 = std::floor(v);
  const double fu = u - u0, fv = v - v0;
  const int64_t i = static_cast<int64_t>(v0) * W + static_cast<int64_t>(u0);
  const float* a = image + i * C;
  const float* b = image + (i + 1) * C;
  const float* c = image + (i + W) * C;
  const float* d = image + (i + W + 1) * C;
  for (int k = 0; k < C; ++k) {
    const double top = a[k] + fu * (b[k] - a[k]);
    const double bottom = c[k] + fu * (d[k] - c[k]);
    out[k] = top + fv * (bottom - top);
  }
}

inline void accumulate(Sums& s, const double* J, double w, double r) {
  for (int i = 0; i < 6; ++i) {
    const double wj = w * J[i];
    for (int j = i; j < 6; ++j) s[kH + 6 * i + j] += wj * J[j];
    s[kG + i] += wj * r;
  }
}

inline void cross(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

}  // namespace

torch::Tensor normal_equations(const torch::Tensor& points, const torch::Tensor& normals,
                               const torch::Tensor& smooth_depth, const torch::Tensor& intensity,
                               const torch::Tensor& ref_stack, const torch::Tensor& ref_smooth_depth,
                               const torch::Tensor& ref_shading, const std::vector<double>& T_base_cam,
                               const std::vector<double>& T_ref_cam, const std::vector<double>& R_rig_ref,
                               const std::vector<double>& R_refcam_rig, const std::vector<double>& intrinsics,
                               const std::vector<double>& settings) {
  for (const auto* t : {&points, &normals, &smooth_depth, &intensity, &ref_stack, &ref_smooth_depth,
                        &ref_shading}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->scalar_type() == torch::kFloat32,
                "icp normal_equations takes contiguous float32 CPU tensors");
  }
  TORCH_CHECK(T_base_cam.size() == 16 && T_ref_cam.size() == 16 && R_rig_ref.size() == 9 &&
              R_refcam_rig.size() == 9 && intrinsics.size() == 4 && settings.size() == 10,
              "icp normal_equations: wrong transform, intrinsics or settings sizes");
  const int64_t n = points.size(0);
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3 && normals.sizes() == points.sizes() &&
              smooth_depth.numel() == n && intensity.numel() == n, "current pixels must be (N, 3), (N, 3), (N), (N)");
  TORCH_CHECK(ref_stack.dim() == 3 && ref_stack.size(2) == 7, "reference stack must be (H, W, 7)");
  const int H = static_cast<int>(ref_stack.size(0)), W = static_cast<int>(ref_stack.size(1));
  TORCH_CHECK(H >= 2 && W >= 2 && ref_smooth_depth.numel() == int64_t(H) * W,
              "reference smooth depth must be (H, W), H, W >= 2");
  const Settings cfg{settings[0], settings[1], settings[2], settings[3], settings[4], settings[5],
                     settings[6] != 0.0, settings[7], settings[8], settings[9] != 0.0};
  const bool photometric = cfg.photometric_sigma > 0;
  TORCH_CHECK(!photometric || (ref_shading.dim() == 3 && ref_shading.size(0) == H && ref_shading.size(1) == W &&
                               ref_shading.size(2) == 3), "reference shading must be (H, W, 3)");
  const double fx = intrinsics[0], fy = intrinsics[1], cx = intrinsics[2], cy = intrinsics[3];
  const float* P = points.data_ptr<float>();
  const float* N = normals.data_ptr<float>();
  const float* Z = smooth_depth.data_ptr<float>();
  const float* I = intensity.data_ptr<float>();
  const float* stack = ref_stack.data_ptr<float>();
  const float* ref_z = ref_smooth_depth.data_ptr<float>();
  const float* shading = photometric ? ref_shading.data_ptr<float>() : nullptr;
  const double* B = T_base_cam.data();
  const double* T = T_ref_cam.data();
  const double* M = R_rig_ref.data();
  const double* Rc = R_refcam_rig.data();

  // Each chunk's sums are kept and added in chunk order, so that a run is repeatable for a
  // given thread count (a lockstep replay must reproduce the offline run).
  std::vector<std::pair<int64_t, Sums>> partial;
  std::mutex merge;
  at::parallel_for(0, n, 4096, [&](int64_t begin, int64_t end) {
    Sums s{};
    for (int64_t k = begin; k < end; ++k) {
      const double pc[3] = {P[3 * k], P[3 * k + 1], P[3 * k + 2]};
      const double nc[3] = {N[3 * k], N[3 * k + 1], N[3 * k + 2]};
      double p[3], n_now[3], q[3];
      for (int i = 0; i < 3; ++i) {
        p[i] = T[4 * i] * pc[0] + T[4 * i + 1] * pc[1] + T[4 * i + 2] * pc[2] + T[4 * i + 3];
        n_now[i] = T[4 * i] * nc[0] + T[4 * i + 1] * nc[1] + T[4 * i + 2] * nc[2];
        q[i] = B[4 * i] * pc[0] + B[4 * i + 1] * pc[1] + B[4 * i + 2] * pc[2] + B[4 * i + 3];
      }
      const double z = p[2];
      if (!(z > 0)) continue;
      const double zc = std::max(z, 1e-6);
      const double uf = p[0] / zc * fx + cx, vf = p[1] / zc * fy + cy;
      const double u = std::nearbyint(uf), v = std::nearbyint(vf);       // torch.round: half to even
      if (!(u >= 0 && u < W && v >= 0 && v < H)) continue;
      const int64_t nearest = static_cast<int64_t>(v) * W + static_cast<int64_t>(u);
      double ref[7];
      if (cfg.bilinear) {
        bilinear<7>(stack, H, W, uf, vf, ref);
        if (!(ref[6] > 0.999)) continue;
        const double norm = std::max(std::sqrt(ref[3] * ref[3] + ref[4] * ref[4] + ref[5] * ref[5]), 1e-12);
        ref[3] /= norm, ref[4] /= norm, ref[5] /= norm;
      } else {
        for (int i = 0; i < 7; ++i) ref[i] = stack[7 * nearest + i];
        if (!(ref[6] > 0.5)) continue;
      }
      double* n_ref = ref + 3;
      if (!(n_now[0] * n_ref[0] + n_now[1] * n_ref[1] + n_now[2] * n_ref[2] > cfg.cos_max_angle)) continue;
      if (cfg.symmetric) {
        for (int i = 0; i < 3; ++i) n_ref[i] += n_now[i];
        const double norm = std::max(std::sqrt(n_ref[0] * n_ref[0] + n_ref[1] * n_ref[1] + n_ref[2] * n_ref[2]),
                                     1e-12);
        for (int i = 0; i < 3; ++i) n_ref[i] /= norm;
      }
      const double offset[3] = {p[0] - ref[0], p[1] - ref[1], p[2] - ref[2]};
      const double r = n_ref[0] * offset[0] + n_ref[1] * offset[1] + n_ref[2] * offset[2];
      if (!(std::sqrt(offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2]) < cfg.max_distance))
        continue;
      const double z_now = Z[k], z_ref = ref_z[nearest];
      const double s_now = cfg.sigma_a + cfg.sigma_b * z_now * z_now;
      const double s_ref = cfg.sigma_a + cfg.sigma_b * z_ref * z_ref;
      const double sigma = std::sqrt(s_now * s_now + s_ref * s_ref);
      const double scaled = r / sigma;
      if (!(std::fabs(scaled) < cfg.outlier_sigmas)) continue;
      double J[6];
      for (int i = 0; i < 3; ++i) J[i] = M[3 * i] * n_ref[0] + M[3 * i + 1] * n_ref[1] + M[3 * i + 2] * n_ref[2];
      cross(q, J, J + 3);
      const double w = huber_weight(scaled, cfg.huber) / (sigma * sigma);
      accumulate(s, J, w, r);
      s[kChi2] += w * r * r;
      s[kCost] += huber_cost(scaled, cfg.huber);
      s[kPairs] += 1.0;
      if (!photometric) continue;
      double shade[3];
      bilinear<3>(shading, H, W, p[0] / z * fx + cx, p[1] / z * fy + cy, shade);
      const double gu = shade[1], gv = shade[2];
      if (!(gu * gu + gv * gv > cfg.min_gradient * cfg.min_gradient)) continue;
      const double rp = shade[0] - I[k];
      const double dp[3] = {gu * fx / z, gv * fy / z, -(gu * fx * p[0] + gv * fy * p[1]) / (z * z)};
      double Jp[6];
      for (int j = 0; j < 3; ++j) Jp[j] = dp[0] * Rc[j] + dp[1] * Rc[3 + j] + dp[2] * Rc[6 + j];
      cross(q, Jp, Jp + 3);
      const double scaled_p = rp / cfg.photometric_sigma;
      const double wp = huber_weight(scaled_p, cfg.huber) / (cfg.photometric_sigma * cfg.photometric_sigma);
      accumulate(s, Jp, wp, rp);
      s[kCostPhoto] += huber_cost(scaled_p, cfg.huber);
    }
    std::lock_guard<std::mutex> lock(merge);
    partial.emplace_back(begin, s);
  });
  std::sort(partial.begin(), partial.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  Sums total{};
  for (const auto& [begin, s] : partial)
    for (int i = 0; i < kSize; ++i) total[i] += s[i];
  for (int i = 0; i < 6; ++i)
    for (int j = 0; j < i; ++j) total[kH + 6 * i + j] = total[kH + 6 * j + i];
  auto out = torch::empty({kSize}, torch::kFloat64);
  std::copy(total.begin(), total.end(), out.data_ptr<double>());
  return out;
}

}  // namespace icp_kernel
