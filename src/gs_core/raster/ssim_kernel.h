// The fused SSIM of the mapping loss (ssim_kernel.cpp), registered by cpu_kernel.cpp's module.
#pragma once
#include <torch/extension.h>

#include <vector>

namespace ssim_kernel {

// Mean SSIM of two (H, W, C) images and, if with_grad, its gradient with respect to `x`.
std::vector<torch::Tensor> mean_ssim(const torch::Tensor& x, const torch::Tensor& y, bool with_grad);

}  // namespace ssim_kernel
