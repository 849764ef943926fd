// bandprec._kernels: the compiled kernels behind bandprec.kernels (dynamics.cpp, band.cpp, kinematics.cpp).
//
// Built against the pin wheel's own libpinocchio_default (setup.py); Pinocchio's explicit
// template instantiations are used, so the arithmetic is the library's own.

#include "common.hpp"

PYBIND11_MODULE(_kernels, m) {
  m.doc() = "Batched Pinocchio dynamics, band Gauss-Newton and task kinematics kernels on threads, GIL released.";
  m.attr("PINOCCHIO_VERSION") = PINOCCHIO_VERSION;
  m.attr("EIGEN_VERSION") = std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) + "." +
                            std::to_string(EIGEN_MINOR_VERSION);
  bandprec::bind_dynamics(m);
  bandprec::bind_band(m);
  bandprec::bind_kinematics(m);
}
