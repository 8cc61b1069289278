// The geometric tracker's normal equations (icp_kernel.cpp), registered by cpu_kernel.cpp's module.
#pragma once
#include <torch/extension.h>

#include <vector>

namespace icp_kernel {

// One camera of the current frame against the same camera of one reference frame: the
// point-to-plane (and, with photometric_sigma > 0, grey-level) normal equations, as
// geometric_tracking.GeometricTracker._normal_equations computes them. Returns a float64
// tensor [H (36, row-major), g (6), chi2, depth cost, photometric cost, pairs].
torch::Tensor normal_equations(const torch::Tensor& points, const torch::Tensor& normals,
                               const torch::Tensor& smooth_depth, const torch::Tensor& intensity,
                               const torch::Tensor& ref_stack, const torch::Tensor& ref_smooth_depth,
                               const torch::Tensor& ref_shading, const std::vector<double>& T_base_cam,
                               const std::vector<double>& T_ref_cam, const std::vector<double>& R_rig_ref,
                               const std::vector<double>& R_refcam_rig, const std::vector<double>& intrinsics,
                               const std::vector<double>& settings);

}  // namespace icp_kernel
