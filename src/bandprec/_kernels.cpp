// bandprec._kernels: batched Pinocchio inverse dynamics and its analytic derivatives.
//
// A Kernel holds a pinocchio::Model rebuilt from the arrays that bandprec.kernels reads off
// the Python model (joint types and axes, parents, placements, inertias, armature, gravity),
// so that no C++ object crosses the boundary between the two Python bindings. Its calls run
// over a batch of states [N, D] on their own threads with the GIL released, one
// pinocchio::Data per thread, and write into the caller's NumPy arrays.
//
// Built against the pin wheel's own libpinocchio_default (setup.py); Pinocchio's explicit
// template instantiations are used, so the arithmetic is the library's own.

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/algorithm/rnea-derivatives.hpp>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace py = pybind11;
namespace pin = pinocchio;

namespace {

using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using RowMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// Joint type codes, shared with bandprec/kernels.py.
enum JointType { RX = 0, RY = 1, RZ = 2, REVOLUTE_UNALIGNED = 3, PX = 4, PY = 5, PZ = 6, PRISMATIC_UNALIGNED = 7 };

pin::JointModel make_joint(int type, const double* axis) {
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

void check_shape(const py::array& a, std::vector<py::ssize_t> shape, const char* name) {
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  for (size_t k = 0; ok && k < shape.size(); ++k) ok = a.shape(k) == shape[k];
  if (!ok) {
    std::string want = "[";
    for (size_t k = 0; k < shape.size(); ++k) want += (k ? ", " : "") + std::to_string(shape[k]);
    throw py::value_error(std::string(name) + " must have shape " + want + "]");
  }
}

// The caller's output array: float64, C-contiguous, writeable, of the given shape; else ValueError.
double* output(py::array& out, std::vector<py::ssize_t> shape, const char* name) {
  if (!py::isinstance<py::array_t<double>>(out) || !(out.flags() & py::array::c_style) || !out.writeable())
    throw py::value_error(std::string(name) + " must be a writeable C-contiguous float64 array");
  check_shape(out, shape, name);
  return static_cast<double*>(out.mutable_data());
}

class Kernel {
 public:
  Kernel(Array parents, Array types, Array axes, Array rotations, Array translations, Array masses, Array levers,
         Array inertias, Array armature, Array gravity) {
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
      const auto id = model_.addJoint(static_cast<pin::JointIndex>(parent),
                                      make_joint(static_cast<int>(types.at(i)), axes.data(i, 0)), pin::SE3(r, p),
                                      "joint" + std::to_string(i + 1));
      model_.inertias[id] = pin::Inertia(masses.at(i), c, inertia);  // set, not appended: no rounding
    }
    check_shape(armature, {model_.nv}, "armature");
    for (int k = 0; k < model_.nv; ++k) model_.armature[k] = armature.at(k);
    model_.gravity.linear() = Eigen::Vector3d(gravity.at(0), gravity.at(1), gravity.at(2));
    model_.gravity.angular().setZero();
  }

  int dof() const { return model_.nv; }

  // tau[i] = RNEA(q[i], v[i], a[i]) + armature * a[i].
  void rnea(Array q, Array v, Array a, py::array out, int threads) {
    const py::ssize_t n = states(q, v, a);
    double* tau = output(out, {n, model_.nv}, "out");
    run(q, v, a, n, threads, [tau](const pin::Model& m, pin::Data& d, py::ssize_t i, const Eigen::VectorXd& qi,
                                   const Eigen::VectorXd& vi, const Eigen::VectorXd& ai) {
      pin::rnea(m, d, qi, vi, ai);
      Eigen::Map<Eigen::VectorXd>(tau + i * m.nv, m.nv) = d.tau;
    });
  }

  // out[i] = (dtau/dq, dtau/dv, dtau/da) at state i, each D x D (dtau/da = M + diag(armature), symmetric).
  void rnea_derivatives(Array q, Array v, Array a, py::array out, int threads) {
    const py::ssize_t n = states(q, v, a);
    const int nv = model_.nv;
    double* der = output(out, {n, 3, nv, nv}, "out");
    run(q, v, a, n, threads, [der](const pin::Model& m, pin::Data& d, py::ssize_t i, const Eigen::VectorXd& qi,
                                   const Eigen::VectorXd& vi, const Eigen::VectorXd& ai) {
      const int nv = m.nv;
      double* block = der + i * 3 * nv * nv;
      std::memset(block, 0, sizeof(double) * 3 * nv * nv);  // entries the algorithm does not write are 0
      Eigen::Map<RowMatrix> dq(block, nv, nv), dv(block + nv * nv, nv, nv);
      Eigen::Map<Eigen::MatrixXd> da(block + 2 * nv * nv, nv, nv);  // symmetric: either storage order
      Eigen::Ref<RowMatrix> rdq(dq), rdv(dv);
      Eigen::Ref<Eigen::MatrixXd> rda(da);
      pin::computeRNEADerivatives(m, d, qi, vi, ai, rdq, rdv, rda);
      da.triangularView<Eigen::StrictlyLower>() = da.transpose().triangularView<Eigen::StrictlyLower>();
    });
  }

 private:
  pin::Model model_;

  py::ssize_t states(const Array& q, const Array& v, const Array& a) const {
    if (q.ndim() != 2 || q.shape(1) != model_.nv)
      throw py::value_error("q must have shape [N, " + std::to_string(model_.nv) + "]");
    check_shape(v, {q.shape(0), model_.nv}, "v");
    check_shape(a, {q.shape(0), model_.nv}, "a");
    return q.shape(0);
  }

  // fn(model, data, i, q_i, v_i, a_i) for every state i, on up to `threads` threads (the caller's one
  // of them), contiguous shares, the GIL released. The first exception of any thread is re-raised.
  template <typename Fn>
  void run(const Array& q, const Array& v, const Array& a, py::ssize_t n, int threads, Fn fn) {
    if (threads < 1) throw py::value_error("threads must be a positive integer, got " + std::to_string(threads));
    const double *pq = q.data(), *pv = v.data(), *pa = a.data();
    const int nv = model_.nv;
    const py::ssize_t workers = std::max<py::ssize_t>(1, std::min<py::ssize_t>(threads, n));
    std::vector<std::exception_ptr> errors(workers);
    auto share = [&](py::ssize_t w) {
      try {
        pin::Data data(model_);
        Eigen::VectorXd qi(nv), vi(nv), ai(nv);
        const py::ssize_t begin = n * w / workers, end = n * (w + 1) / workers;
        for (py::ssize_t i = begin; i < end; ++i) {
          qi = Eigen::Map<const Eigen::VectorXd>(pq + i * nv, nv);
          vi = Eigen::Map<const Eigen::VectorXd>(pv + i * nv, nv);
          ai = Eigen::Map<const Eigen::VectorXd>(pa + i * nv, nv);
          fn(model_, data, i, qi, vi, ai);
        }
      } catch (...) {
        errors[w] = std::current_exception();
      }
    };
    {
      py::gil_scoped_release release;
      std::vector<std::thread> pool;
      pool.reserve(workers - 1);
      for (py::ssize_t w = 1; w < workers; ++w) pool.emplace_back(share, w);
      share(0);
      for (auto& t : pool) t.join();
    }
    for (auto& e : errors)
      if (e) std::rethrow_exception(e);
  }
};

}  // namespace

PYBIND11_MODULE(_kernels, m) {
  m.doc() = "Batched Pinocchio inverse dynamics and derivatives on threads, GIL released (bandprec.kernels).";
  m.attr("PINOCCHIO_VERSION") = PINOCCHIO_VERSION;
  m.attr("EIGEN_VERSION") = std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) + "." +
                            std::to_string(EIGEN_MINOR_VERSION);
  py::class_<Kernel>(m, "Kernel")
      .def(py::init<Array, Array, Array, Array, Array, Array, Array, Array, Array, Array>(), py::arg("parents"),
           py::arg("types"), py::arg("axes"), py::arg("rotations"), py::arg("translations"), py::arg("masses"),
           py::arg("levers"), py::arg("inertias"), py::arg("armature"), py::arg("gravity"))
      .def_property_readonly("dof", &Kernel::dof)
      .def("rnea", &Kernel::rnea, py::arg("q"), py::arg("v"), py::arg("a"), py::arg("out"), py::arg("threads"))
      .def("rnea_derivatives", &Kernel::rnea_derivatives, py::arg("q"), py::arg("v"), py::arg("a"), py::arg("out"),
           py::arg("threads"));
}
