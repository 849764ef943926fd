// Batched frame kinematics for the task losses (bandprec.kinematics_kernels): placements, frame
// Jacobians and frame velocities with their derivatives, all in LOCAL_WORLD_ALIGNED axes.
//
// A Kinematics holds a pinocchio::Model rebuilt from bandprec.kernels' arrays and the model's frames
// as (parent joint, placement) pairs, so no C++ object crosses between the two Python bindings. Each
// call runs over a batch [N, D] on its own threads with the GIL released (parallel_for), one
// pinocchio::Data per thread, with Pinocchio's own algorithms, and writes into the caller's arrays.

#include <pinocchio/algorithm/frames-derivatives.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics-derivatives.hpp>
#include <pinocchio/algorithm/kinematics.hpp>

#include <pybind11/stl.h>

#include <utility>

#include "common.hpp"

namespace bandprec {
namespace {

using Matrix6x = Eigen::Matrix<double, 6, Eigen::Dynamic>;
using RowMatrix6x = Eigen::Matrix<double, 6, Eigen::Dynamic, Eigen::RowMajor>;
using RowMatrix3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;

class Kinematics {
 public:
  Kinematics(Array parents, Array types, Array axes, Array rotations, Array translations, Array masses,
             Array levers, Array inertias, Array armature, Array gravity, Array frame_parents,
             Array frame_rotations, Array frame_translations)
      : model_(build_model(parents, types, axes, rotations, translations, masses, levers, inertias, armature,
                           gravity)) {
    const py::ssize_t f = frame_parents.ndim() == 1 ? frame_parents.shape(0) : -1;
    if (f < 0) throw py::value_error("frame_parents must have shape [F]");
    check_shape(frame_rotations, {f, 3, 3}, "frame_rotations");
    check_shape(frame_translations, {f, 3}, "frame_translations");
    for (py::ssize_t i = 0; i < f; ++i) {
      const double parent = frame_parents.at(i);
      if (!(parent >= 0 && parent < model_.njoints) || parent != static_cast<int>(parent))
        throw py::value_error("frame " + std::to_string(i) + " has no parent joint " + std::to_string(parent));
      Eigen::Matrix3d r;
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) r(a, b) = frame_rotations.at(i, a, b);
      const Eigen::Vector3d p(frame_translations.at(i, 0), frame_translations.at(i, 1), frame_translations.at(i, 2));
      frames_.emplace_back(static_cast<pin::JointIndex>(parent), pin::SE3(r, p));
    }
  }

  int dof() const { return model_.nv; }
  py::ssize_t frames() const { return static_cast<py::ssize_t>(frames_.size()); }

  // p[i, f], R[i, f]: the world placement of frames[f] at q[i] (oMi[parent] * placement, after one
  // forwardKinematics per state); with jac (not None) also their LOCAL_WORLD_ALIGNED Jacobians [N, F, 6, D]
  // (one computeJointJacobians per state, getFrameJacobian per frame).
  void placement(Array q, std::vector<int> frames, py::array p_out, py::array r_out, py::object jac_out, int threads) {
    const py::ssize_t n = states(q, nullptr);
    const py::ssize_t count = static_cast<py::ssize_t>(frames.size());
    std::vector<std::pair<pin::JointIndex, pin::SE3>> chosen;
    for (int f : frames) chosen.push_back(frame_of(f));
    const int nv = model_.nv;
    double* p = output(p_out, {n, count, 3}, "p");
    double* r = output(r_out, {n, count, 3, 3}, "R");
    double* jac = optional_output(jac_out, {n, count, 6, nv}, "jacobian");
    const double* pq = q.data();
    parallel_for(n, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
      pin::Data data(model_);
      Eigen::VectorXd qi(nv);
      Matrix6x j(6, nv);
      for (py::ssize_t i = begin; i < end; ++i) {
        qi = Eigen::Map<const Eigen::VectorXd>(pq + i * nv, nv);
        if (jac)
          pin::computeJointJacobians(model_, data, qi);  // forwardKinematics included
        else
          pin::forwardKinematics(model_, data, qi);
        for (py::ssize_t f = 0; f < count; ++f) {
          const auto& [joint, placement] = chosen[f];
          const py::ssize_t at = i * count + f;
          if (jac) {
            j.setZero();
            pin::getFrameJacobian(model_, data, joint, placement, pin::LOCAL_WORLD_ALIGNED, j);
            Eigen::Map<RowMatrix6x>(jac + at * 6 * nv, 6, nv) = j;
          }
          const pin::SE3 oMf = data.oMi[joint] * placement;
          Eigen::Map<Eigen::Vector3d>(p + 3 * at) = oMf.translation();
          Eigen::Map<RowMatrix3>(r + 9 * at) = oMf.rotation();
        }
      }
    });
  }

  // out[i]: the frame's LOCAL_WORLD_ALIGNED twist (linear velocity of its origin, angular velocity) at
  // (q[i], qdot[i]), [N, 6]. With dq (not None) also d twist / dq [N, 6, D] and with jac the Jacobian
  // d twist / d qdot [N, 6, D] (computeForwardKinematicsDerivatives, getFrameVelocityDerivatives). Pinocchio's
  // LOCAL_WORLD_ALIGNED derivative is that of the spatial velocity, so the twist's comes from the LOCAL one:
  // x = R x_local gives dx/dq = R dx_local/dq - [x]x J_angular for x = v, w.
  void velocity(Array q, Array qdot, int frame, py::array out, py::object dq_out, py::object jac_out, int threads) {
    const py::ssize_t n = states(q, &qdot);
    const pin::JointIndex joint = frame_of(frame).first;
    const pin::SE3 placement = frame_of(frame).second;
    const int nv = model_.nv;
    double* twist = output(out, {n, 6}, "out");
    double* dq = optional_output(dq_out, {n, 6, nv}, "dq");
    double* jac = optional_output(jac_out, {n, 6, nv}, "jacobian");
    const double *pq = q.data(), *pv = qdot.data();
    parallel_for(n, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
      pin::Data data(model_);
      Eigen::VectorXd qi(nv), vi(nv), zero = Eigen::VectorXd::Zero(nv);
      Matrix6x local_dq(6, nv), local_dv(6, nv), j(6, nv), d(6, nv);
      for (py::ssize_t i = begin; i < end; ++i) {
        qi = Eigen::Map<const Eigen::VectorXd>(pq + i * nv, nv);
        vi = Eigen::Map<const Eigen::VectorXd>(pv + i * nv, nv);
        Eigen::Map<Eigen::Matrix<double, 6, 1>> x(twist + 6 * i);
        if (!dq && !jac) {
          pin::forwardKinematics(model_, data, qi, vi);
          x = pin::getFrameVelocity(model_, data, joint, placement, pin::LOCAL_WORLD_ALIGNED).toVector();
          continue;
        }
        pin::computeForwardKinematicsDerivatives(model_, data, qi, vi, zero);
        local_dq.setZero();
        local_dv.setZero();
        pin::getFrameVelocityDerivatives(model_, data, joint, placement, pin::LOCAL, local_dq, local_dv);
        const Eigen::Matrix3d rot = data.oMi[joint].rotation() * placement.rotation();
        const pin::Motion local = pin::getFrameVelocity(model_, data, joint, placement, pin::LOCAL);
        const Eigen::Vector3d v = rot * local.linear(), w = rot * local.angular();
        x.head<3>() = v;
        x.tail<3>() = w;
        j.topRows<3>() = rot * local_dv.topRows<3>();  // d twist / d qdot: the LOCAL_WORLD_ALIGNED Jacobian
        j.bottomRows<3>() = rot * local_dv.bottomRows<3>();
        if (jac) Eigen::Map<RowMatrix6x>(jac + i * 6 * nv, 6, nv) = j;
        if (dq) {
          d.topRows<3>() = rot * local_dq.topRows<3>() - pin::skew(v) * j.bottomRows<3>();
          d.bottomRows<3>() = rot * local_dq.bottomRows<3>() - pin::skew(w) * j.bottomRows<3>();
          Eigen::Map<RowMatrix6x>(dq + i * 6 * nv, 6, nv) = d;
        }
      }
    });
  }

 private:
  pin::Model model_;
  std::vector<std::pair<pin::JointIndex, pin::SE3>> frames_;

  const std::pair<pin::JointIndex, pin::SE3>& frame_of(int frame) const {
    if (frame < 0 || frame >= static_cast<int>(frames_.size()))
      throw py::value_error("frame index " + std::to_string(frame) + " is out of range 0.." +
                            std::to_string(static_cast<int>(frames_.size()) - 1));
    return frames_[frame];
  }

  py::ssize_t states(const Array& q, const Array* qdot) const {
    if (q.ndim() != 2 || q.shape(1) != model_.nv)
      throw py::value_error("q must have shape [N, " + std::to_string(model_.nv) + "]");
    if (qdot) check_shape(*qdot, {q.shape(0), model_.nv}, "qdot");
    return q.shape(0);
  }

  static double* optional_output(py::object& out, std::vector<py::ssize_t> shape, const char* name) {
    if (out.is_none()) return nullptr;
    py::array a = out.cast<py::array>();
    return output(a, std::move(shape), name);
  }
};

}  // namespace

void bind_kinematics(py::module_& m) {
  py::class_<Kinematics>(m, "Kinematics")
      .def(py::init<Array, Array, Array, Array, Array, Array, Array, Array, Array, Array, Array, Array, Array>(),
           py::arg("parents"), py::arg("types"), py::arg("axes"), py::arg("rotations"), py::arg("translations"),
           py::arg("masses"), py::arg("levers"), py::arg("inertias"), py::arg("armature"), py::arg("gravity"),
           py::arg("frame_parents"), py::arg("frame_rotations"), py::arg("frame_translations"))
      .def_property_readonly("dof", &Kinematics::dof)
      .def_property_readonly("frames", &Kinematics::frames)
      .def("placement", &Kinematics::placement, py::arg("q"), py::arg("frames"), py::arg("p"), py::arg("R"),
           py::arg("jacobian"), py::arg("threads"))
      .def("velocity", &Kinematics::velocity, py::arg("q"), py::arg("qdot"), py::arg("frame"), py::arg("out"),
           py::arg("dq"), py::arg("jacobian"), py::arg("threads"));
}

}  // namespace bandprec
