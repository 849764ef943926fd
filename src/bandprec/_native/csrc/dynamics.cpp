// Batched Pinocchio inverse dynamics and its analytic derivatives (bandprec.dynamics).
//
// A Kernel holds a pinocchio::Model rebuilt from the arrays that bandprec.kernels reads off the
// Python model, so that no C++ object crosses the boundary between the two Python bindings. Its
// calls run over a batch of states [N, D] on their own threads with the GIL released, one
// pinocchio::Data per thread, and write into the caller's NumPy arrays.

#include <pinocchio/algorithm/rnea-derivatives.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <cstring>

#include "common.hpp"

namespace bandprec {
namespace {

class Kernel {
 public:
  Kernel(Array parents, Array types, Array axes, Array rotations, Array translations, Array masses, Array levers,
         Array inertias, Array armature, Array gravity)
      : model_(build_model(parents, types, axes, rotations, translations, masses, levers, inertias, armature,
                           gravity)) {}

  int dof() const { return model_.nv; }

  // tau[i] = RNEA(q[i], v[i], a[i]) + armature * a[i].
  void rnea(Array q, Array v, Array a, py::array out, int threads) {
    const py::ssize_t n = states(q, v, a);
    double* tau = output(out, {n, model_.nv}, "out");
    run(q, v, a, n, threads, [&](pin::Data& d, py::ssize_t i, const Eigen::VectorXd& qi, const Eigen::VectorXd& vi,
                                 const Eigen::VectorXd& ai) {
      pin::rnea(model_, d, qi, vi, ai);
      Eigen::Map<Eigen::VectorXd>(tau + i * model_.nv, model_.nv) = d.tau;
    });
  }

  // out[i] = (dtau/dq, dtau/dv, dtau/da) at state i, each D x D (dtau/da = M + diag(armature), symmetric).
  void rnea_derivatives(Array q, Array v, Array a, py::array out, int threads) {
    const py::ssize_t n = states(q, v, a);
    const int nv = model_.nv;
    double* der = output(out, {n, 3, nv, nv}, "out");
    run(q, v, a, n, threads, [&](pin::Data& d, py::ssize_t i, const Eigen::VectorXd& qi, const Eigen::VectorXd& vi,
                                 const Eigen::VectorXd& ai) {
      double* block = der + i * 3 * nv * nv;
      std::memset(block, 0, sizeof(double) * 3 * nv * nv);  // entries the algorithm does not write are 0
      Eigen::Map<RowMatrix> dq(block, nv, nv), dv(block + nv * nv, nv, nv);
      Eigen::Map<Eigen::MatrixXd> da(block + 2 * nv * nv, nv, nv);  // symmetric: either storage order
      Eigen::Ref<RowMatrix> rdq(dq), rdv(dv);
      Eigen::Ref<Eigen::MatrixXd> rda(da);
      pin::computeRNEADerivatives(model_, d, qi, vi, ai, rdq, rdv, rda);
      da.triangularView<Eigen::StrictlyLower>() = da.transpose().triangularView<Eigen::StrictlyLower>();
    });
  }

  // The knot Jacobian of the torques (eq. 7 through eqs. 5, 6): out[i, r, s, c] = sum_k coef[k, s] * D_k[r, c],
  // D_0, D_1, D_2 = dtau/dq, dtau/dv, dtau/da at state i; coef [3, S] holds the stencil's coefficients of
  // q_t, v_t and a_t for the knot t + offsets[s]. No [N, 3, D, D] array is formed.
  void torque_jacobian(Array q, Array v, Array a, Array coef, py::array out, int threads) {
    const py::ssize_t n = states(q, v, a);
    const int nv = model_.nv;
    if (coef.ndim() != 2 || coef.shape(0) != 3) throw py::value_error("coef must have shape [3, S]");
    const int slots = static_cast<int>(coef.shape(1));
    double* jac = output(out, {n, nv, slots, nv}, "out");
    const double* c = coef.data();
    run(q, v, a, n, threads, [&, jac, c](pin::Data& d, py::ssize_t i, const Eigen::VectorXd& qi,
                                         const Eigen::VectorXd& vi, const Eigen::VectorXd& ai) {
      pin::computeRNEADerivatives(model_, d, qi, vi, ai);  // into d.dtau_dq, d.dtau_dv, d.M (upper triangle)
      const Eigen::MatrixXd& dq = d.dtau_dq;
      const Eigen::MatrixXd& dv = d.dtau_dv;
      const Eigen::MatrixXd& m = d.M;
      double* row = jac + i * nv * slots * nv;
      for (int r = 0; r < nv; ++r)
        for (int s = 0; s < slots; ++s)
          for (int col = 0; col < nv; ++col) {
            const double mass = r <= col ? m(r, col) : m(col, r);
            row[(r * slots + s) * nv + col] = c[s] * dq(r, col) + c[slots + s] * dv(r, col) + c[2 * slots + s] * mass;
          }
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

  // fn(data, i, q_i, v_i, a_i) for every state i (parallel_for), one pinocchio::Data per share.
  template <typename Fn>
  void run(const Array& q, const Array& v, const Array& a, py::ssize_t n, int threads, Fn fn) {
    const double *pq = q.data(), *pv = v.data(), *pa = a.data();
    const int nv = model_.nv;
    parallel_for(n, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
      pin::Data data(model_);
      Eigen::VectorXd qi(nv), vi(nv), ai(nv);
      for (py::ssize_t i = begin; i < end; ++i) {
        qi = Eigen::Map<const Eigen::VectorXd>(pq + i * nv, nv);
        vi = Eigen::Map<const Eigen::VectorXd>(pv + i * nv, nv);
        ai = Eigen::Map<const Eigen::VectorXd>(pa + i * nv, nv);
        fn(data, i, qi, vi, ai);
      }
    });
  }
};

}  // namespace

void bind_dynamics(py::module_& m) {
  py::class_<Kernel>(m, "Kernel")
      .def(py::init<Array, Array, Array, Array, Array, Array, Array, Array, Array, Array>(), py::arg("parents"),
           py::arg("types"), py::arg("axes"), py::arg("rotations"), py::arg("translations"), py::arg("masses"),
           py::arg("levers"), py::arg("inertias"), py::arg("armature"), py::arg("gravity"))
      .def_property_readonly("dof", &Kernel::dof)
      .def("rnea", &Kernel::rnea, py::arg("q"), py::arg("v"), py::arg("a"), py::arg("out"), py::arg("threads"))
      .def("rnea_derivatives", &Kernel::rnea_derivatives, py::arg("q"), py::arg("v"), py::arg("a"), py::arg("out"),
           py::arg("threads"))
      .def("torque_jacobian", &Kernel::torque_jacobian, py::arg("q"), py::arg("v"), py::arg("a"), py::arg("coef"),
           py::arg("out"), py::arg("threads"));
}

}  // namespace bandprec
