// Shared pieces of bandprec._kernels: array checks, the model rebuilt from arrays, and the
// batch's threads (GIL released, contiguous shares, the first exception re-raised).
#pragma once

#include <pinocchio/multibody.hpp>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <atomic>
#include <exception>
#include <string>
#include <thread>
#include <vector>

namespace bandprec {

namespace py = pybind11;
namespace pin = pinocchio;

using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using RowMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// Joint type codes, shared with bandprec/kernels.py.
enum JointType { RX = 0, RY = 1, RZ = 2, REVOLUTE_UNALIGNED = 3, PX = 4, PY = 5, PZ = 6, PRISMATIC_UNALIGNED = 7 };

inline pin::JointModel make_joint(int type, const double* axis) {
  const Eigen::Vector3d u(axis[0], axis[1], axis[2]);
  switch (type) {
    case RX: return pin::JointModelRX();
    case RY: return pin::JointModelRY();
    case RZ: return pin::JointModelRZ();
    case REVOLUTE_UNALIGNED: return pin::JointModelRevoluteUnaligned(u);
    case PX: return pin::JointModelPX();
    case PY: return pin::JointModelPY();
    case PZ: return pin::JointModelPZ();
    case PRISMATIC_UNALIGNED: return pin::JointModelPrismaticUnaligned(u);
    default: throw std::invalid_argument("unknown joint type code " + std::to_string(type));
  }
}

inline void check_shape(const py::array& a, std::vector<py::ssize_t> shape, const char* name) {
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  for (size_t k = 0; ok && k < shape.size(); ++k) ok = a.shape(k) == shape[k];
  if (!ok) {
    std::string want = "[", got = "[";
    for (size_t k = 0; k < shape.size(); ++k) want += (k ? ", " : "") + std::to_string(shape[k]);
    for (py::ssize_t k = 0; k < a.ndim(); ++k) got += (k ? ", " : "") + std::to_string(a.shape(k));
    throw py::value_error(std::string(name) + " must have shape " + want + "], got " + got + "]");
  }
}

// The caller's output array: float64, C-contiguous, writeable, of the given shape; else ValueError.
inline double* output(py::array& out, std::vector<py::ssize_t> shape, const char* name) {
  if (!py::isinstance<py::array_t<double>>(out) || !(out.flags() & py::array::c_style) || !out.writeable())
    throw py::value_error(std::string(name) + " must be a writeable C-contiguous float64 array");
  check_shape(out, shape, name);
  return static_cast<double*>(out.mutable_data());
}

inline int thread_count(int threads) {
  if (threads < 1) throw py::value_error("threads must be a positive integer, got " + std::to_string(threads));
  return threads;
}

// The model of bandprec/kernels.py's arrays (joint types and axes, parents, placements, inertias,
// armature, gravity), rebuilt with Pinocchio's own addJoint.
inline pin::Model build_model(const Array& parents, const Array& types, const Array& axes, const Array& rotations,
                              const Array& translations, const Array& masses, const Array& levers,
                              const Array& inertias, const Array& armature, const Array& gravity) {
  pin::Model model;
  const py::ssize_t n = parents.shape(0);
  check_shape(types, {n}, "types");
  check_shape(axes, {n, 3}, "axes");
  check_shape(rotations, {n, 3, 3}, "rotations");
  check_shape(translations, {n, 3}, "translations");
  check_shape(masses, {n}, "masses");
  check_shape(levers, {n, 3}, "levers");
  check_shape(inertias, {n, 3, 3}, "inertias");
  check_shape(gravity, {3}, "gravity");
  for (py::ssize_t i = 0; i < n; ++i) {
    const int parent = static_cast<int>(parents.at(i));
    if (parent < 0 || parent > i) throw py::value_error("joint " + std::to_string(i + 1) + " has no earlier parent");
    Eigen::Matrix3d r, inertia;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        r(a, b) = rotations.at(i, a, b);
        inertia(a, b) = inertias.at(i, a, b);
      }
    const Eigen::Vector3d p(translations.at(i, 0), translations.at(i, 1), translations.at(i, 2));
    const Eigen::Vector3d c(levers.at(i, 0), levers.at(i, 1), levers.at(i, 2));
    const auto id = model.addJoint(static_cast<pin::JointIndex>(parent),
                                   make_joint(static_cast<int>(types.at(i)), axes.data(i, 0)), pin::SE3(r, p),
                                   "joint" + std::to_string(i + 1));
    model.inertias[id] = pin::Inertia(masses.at(i), c, inertia);  // set, not appended: no rounding
  }
  check_shape(armature, {model.nv}, "armature");
  for (int k = 0; k < model.nv; ++k) model.armature[k] = armature.at(k);
  model.gravity.linear() = Eigen::Vector3d(gravity.at(0), gravity.at(1), gravity.at(2));
  model.gravity.angular().setZero();
  return model;
}

// share(w, begin, end) over 0..n-1 on up to `threads` threads (the caller's one of them), the GIL released:
// one contiguous share per thread, or with grain > 0 chunks of `grain` items taken in turn by whichever
// thread is free (for items of uneven cost). The first exception of any share is re-raised.
template <typename Share>
void parallel_for(py::ssize_t n, int threads, Share share, py::ssize_t grain = 0) {
  const py::ssize_t workers = std::max<py::ssize_t>(1, std::min<py::ssize_t>(thread_count(threads), n));
  std::vector<std::exception_ptr> errors(workers);
  std::atomic<py::ssize_t> next{0};
  auto guarded = [&](py::ssize_t w) {
    try {
      if (grain <= 0) {
        share(w, n * w / workers, n * (w + 1) / workers);
        return;
      }
      for (py::ssize_t begin = next.fetch_add(grain); begin < n; begin = next.fetch_add(grain))
        share(w, begin, std::min(n, begin + grain));
    } catch (...) {
      errors[w] = std::current_exception();
    }
  };
  {
    py::gil_scoped_release release;
    std::vector<std::thread> pool;
    py::ssize_t started = 1;
    try {
      pool.reserve(workers - 1);
      for (; started < workers; ++started) pool.emplace_back(guarded, started);
    } catch (...) {  // the OS refused a thread: the calling thread takes the shares that found none
    }
    guarded(0);
    if (grain <= 0)
      for (py::ssize_t w = started; w < workers; ++w) guarded(w);
    for (auto& t : pool) t.join();
  }
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

void bind_dynamics(py::module_& m);
void bind_band(py::module_& m);
void bind_kinematics(py::module_& m);

}  // namespace bandprec
