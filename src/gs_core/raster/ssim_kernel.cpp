// Fused mean SSIM of two (H, W, C) images and its gradient with respect to the first, for the
// mapping loss's D-SSIM term. The rule is metrics.ssim_map's (the specification): an 11-tap
// Gaussian window (sigma 1.5), valid windows only, C1 = 0.01^2, C2 = 0.03^2, population
// (co)variances, the mean over every valid pixel and channel.
//
// Why a kernel: through torch the term is five grouped convolutions forward, their
// transposes backward and some twenty full-image temporaries, about 12 ms for one 320x240
// camera on two cores, a third of a mapping iteration. Here the loss is a scalar, so the
// forward pass produces the gradient as well, and every pass is a contiguous multiply-add over
// a row of the (H, W, C) image: the window is separable, and along a row the tap k of channel c
// sits k * C floats further on, so each tap is one vectorisable sweep over the row.
//
// Gradient: with the local moments m_x, m_y, s_xx, s_yy, s_xy of an output entry p,
// S = A1 A2 / (B1 B2), A1 = 2 m_x m_y + C1, A2 = 2 (s_xy - m_x m_y) + C2,
// B1 = m_x^2 + m_y^2 + C1, B2 = (s_xx - m_x^2) + (s_yy - m_y^2) + C2, and
// dS/dx(q) = sum_p w(q - p) [dS/dm_x(p) + 2 x(q) dS/ds_xx(p) + y(q) dS/ds_xy(p)],
// i.e. the window's transpose applied to three per-entry coefficient maps.
#include "ssim_kernel.h"

#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace ssim_kernel {
namespace {

constexpr int kWindow = 11;
constexpr int kMargin = kWindow / 2;
constexpr double kSigma = 1.5;
constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;

// out += a * in, and out += a * p * q: the sweeps every pass is made of (restrict: the
// compiler may vectorise them).
template <typename T>
inline void axpy(T* __restrict__ out, const T* __restrict__ in, T a, int64_t n) {
  for (int64_t i = 0; i < n; ++i) out[i] += a * in[i];
}

template <typename T>
inline void axpy_product(T* __restrict__ out, const T* __restrict__ p, const T* __restrict__ q, T a, int64_t n) {
  for (int64_t i = 0; i < n; ++i) out[i] += a * (p[i] * q[i]);
}

// SSIM of each entry from its moments and, WithGrad, dS/dm_x, dS/ds_xx, dS/ds_xy.
template <typename T, bool WithGrad>
void entries(const T* __restrict__ mx, const T* __restrict__ my, const T* __restrict__ sxx,
             const T* __restrict__ syy, const T* __restrict__ sxy, T* __restrict__ value,
             T* __restrict__ d_mx, T* __restrict__ d_sxx, T* __restrict__ d_sxy, int64_t n) {
  const T c1 = T(kC1), c2 = T(kC2);
  for (int64_t i = 0; i < n; ++i) {
    const T a1 = T(2) * mx[i] * my[i] + c1;
    const T a2 = T(2) * (sxy[i] - mx[i] * my[i]) + c2;
    const T b1 = mx[i] * mx[i] + my[i] * my[i] + c1;
    const T b2 = (sxx[i] - mx[i] * mx[i]) + (syy[i] - my[i] * my[i]) + c2;
    const T d = b1 * b2;
    const T s = (a1 * a2) / d;
    value[i] = s;
    if constexpr (WithGrad) {
      d_mx[i] = (T(2) * my[i] * (a2 - a1) - s * T(2) * mx[i] * (b2 - b1)) / d;
      d_sxx[i] = -s * b1 / d;
      d_sxy[i] = T(2) * a1 / d;
    }
  }
}

template <typename T>
std::vector<T> window() {
  // Computed as metrics.gaussian_window computes it, in T.
  std::vector<T> g(kWindow);
  T total = T(0);
  for (int k = 0; k < kWindow; ++k) {
    const T d = T(k - kMargin);
    g[k] = std::exp(-(d * d) / T(2 * kSigma * kSigma));
    total += g[k];
  }
  for (auto& v : g) v /= total;
  return g;
}

template <typename T>
std::vector<torch::Tensor> mean_ssim_impl(const torch::Tensor& x_t, const torch::Tensor& y_t, bool with_grad) {
  const int64_t H = x_t.size(0), W = x_t.size(1), C = x_t.size(2);
  const int64_t row = W * C;                  // floats in an image row
  const int64_t vrow = (W - 2 * kMargin) * C;  // floats in a row of valid windows
  const int64_t vh = H - 2 * kMargin;
  const T* x = x_t.data_ptr<T>();
  const T* y = y_t.data_ptr<T>();
  const std::vector<T> g = window<T>();

  // Horizontal pass: five moment planes of H x vrow.
  enum { kX, kY, kXX, kYY, kXY, kMoments };
  std::vector<T> horizontal(static_cast<size_t>(kMoments * H * vrow));
  at::parallel_for(0, H, 8, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* xr = x + r * row;
      const T* yr = y + r * row;
      T* h[kMoments];
      for (int m = 0; m < kMoments; ++m) {
        h[m] = horizontal.data() + (m * H + r) * vrow;
        std::fill(h[m], h[m] + vrow, T(0));
      }
      for (int k = 0; k < kWindow; ++k) {
        const T gk = g[k];
        const T* xs = xr + k * C;
        const T* ys = yr + k * C;
        axpy(h[kX], xs, gk, vrow);
        axpy(h[kY], ys, gk, vrow);
        axpy_product(h[kXX], xs, xs, gk, vrow);
        axpy_product(h[kYY], ys, ys, gk, vrow);
        axpy_product(h[kXY], xs, ys, gk, vrow);
      }
    }
  });

  // Vertical pass and the SSIM of every entry; per-row sums keep the total independent of the
  // thread count.
  std::vector<double> row_sums(static_cast<size_t>(vh), 0.0);
  std::vector<T> coef;  // d S / d(m_x, s_xx, s_xy): three planes of vh x vrow
  if (with_grad) coef.resize(static_cast<size_t>(3 * vh * vrow));
  at::parallel_for(0, vh, 4, [&](int64_t begin, int64_t end) {
    std::vector<T> moments(static_cast<size_t>(kMoments * vrow));
    std::vector<T> ssim_row(static_cast<size_t>(vrow));
    for (int64_t r = begin; r < end; ++r) {
      std::fill(moments.begin(), moments.end(), T(0));
      for (int m = 0; m < kMoments; ++m) {
        for (int k = 0; k < kWindow; ++k) {
          axpy(moments.data() + m * vrow, horizontal.data() + (m * H + r + k) * vrow, g[k], vrow);
        }
      }
      const T* planes = moments.data();
      if (with_grad) {
        entries<T, true>(planes + kX * vrow, planes + kY * vrow, planes + kXX * vrow, planes + kYY * vrow, planes + kXY * vrow,
                         ssim_row.data(), coef.data() + (0 * vh + r) * vrow, coef.data() + (1 * vh + r) * vrow,
                         coef.data() + (2 * vh + r) * vrow, vrow);
      } else {
        entries<T, false>(planes + kX * vrow, planes + kY * vrow, planes + kXX * vrow, planes + kYY * vrow, planes + kXY * vrow,
                          ssim_row.data(), nullptr, nullptr, nullptr, vrow);
      }
      const T* values = ssim_row.data();
      double sum = 0.0;
      for (int64_t i = 0; i < vrow; ++i) sum += double(values[i]);
      row_sums[r] = sum;
    }
  });
  double total = 0.0;
  for (double s : row_sums) total += s;
  const double count = double(vh) * double(vrow);
  auto value = torch::full({}, total / count, x_t.options());
  if (!with_grad) return {value};

  // The window's transpose: for image row r, the valid rows r - k (vertical gather), then
  // within the row each valid entry i reaches i + k * C (horizontal scatter).
  auto grad_t = torch::empty_like(x_t);
  T* grad = grad_t.data_ptr<T>();
  const T scale = T(1.0 / count);
  at::parallel_for(0, H, 8, [&](int64_t begin, int64_t end) {
    std::vector<T> column(static_cast<size_t>(3 * vrow));
    std::vector<T> spread(static_cast<size_t>(3 * row));
    for (int64_t r = begin; r < end; ++r) {
      std::fill(column.begin(), column.end(), T(0));
      for (int k = 0; k < kWindow; ++k) {
        const int64_t source = r - k;
        if (source < 0 || source >= vh) continue;
        for (int m = 0; m < 3; ++m) {
          axpy(column.data() + m * vrow, coef.data() + (m * vh + source) * vrow, g[k], vrow);
        }
      }
      std::fill(spread.begin(), spread.end(), T(0));
      for (int k = 0; k < kWindow; ++k) {
        for (int m = 0; m < 3; ++m) {
          axpy(spread.data() + m * row + k * C, column.data() + m * vrow, g[k], vrow);
        }
      }
      const T* xr = x + r * row;
      const T* yr = y + r * row;
      const T* u_mx = spread.data();
      const T* u_sxx = spread.data() + row;
      const T* u_sxy = spread.data() + 2 * row;
      T* gr = grad + r * row;
      for (int64_t i = 0; i < row; ++i) {
        gr[i] = scale * (u_mx[i] + T(2) * xr[i] * u_sxx[i] + yr[i] * u_sxy[i]);
      }
    }
  });
  return {value, grad_t};
}

}  // namespace

std::vector<torch::Tensor> mean_ssim(const torch::Tensor& x, const torch::Tensor& y, bool with_grad) {
  TORCH_CHECK(x.dim() == 3 && x.sizes() == y.sizes(), "SSIM takes two (H, W, C) images of one shape");
  TORCH_CHECK(x.size(0) >= kWindow && x.size(1) >= kWindow, "SSIM needs images of at least 11x11 pixels");
  TORCH_CHECK(x.is_contiguous() && y.is_contiguous() && x.device().is_cpu() && y.device().is_cpu(),
              "SSIM takes contiguous CPU tensors");
  TORCH_CHECK(x.scalar_type() == y.scalar_type(), "SSIM takes two images of one dtype");
  return AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "mean_ssim", [&] {
    return mean_ssim_impl<scalar_t>(x, y, with_grad);
  });
}

}  // namespace ssim_kernel
