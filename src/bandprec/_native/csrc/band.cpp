// The band Gauss-Newton kernels (bandprec.band, bandprec.trust_region): H = sum_t J_t^T W_t J_t and
// g = sum_t J_t^T c_t assembled from block stencils, H x, the batched band Cholesky solve and the
// trust-region steps, one sample per thread share, the GIL released.
//
// Layout (bandprec/band.py): n knots of d unknowns, band storage ab[b, j, r] = H[j + r, j], which is
// LAPACK's lower band array AB (ldab = u + 1) in column-major order. LAPACK is SciPy's own
// (scipy.linalg.cython_lapack), called through the function pointers SciPy exports for Cython.

#include <Eigen/Cholesky>
#include <Eigen/Core>

#include <cmath>
#include <cstring>
#include <limits>
#include <optional>

#include "common.hpp"

namespace bandprec {
namespace {

using Strided = py::array_t<double, py::array::forcecast>;  // any strides (broadcast views stay views)

// ---------------------------------------------------------------------------------------------- LAPACK

using dpbtrf_t = void(char*, int*, int*, double*, int*, int*);
using dpbtrs_t = void(char*, int*, int*, int*, double*, int*, double*, int*, int*);
using dpbsv_t = void(char*, int*, int*, int*, double*, int*, double*, int*, int*);

struct Lapack {
  dpbtrf_t* dpbtrf;
  dpbtrs_t* dpbtrs;
  dpbsv_t* dpbsv;
};

template <typename F>
F* lapack_function(const py::dict& capi, const char* name) {
  py::object capsule = capi[name];
  void* ptr = PyCapsule_GetPointer(capsule.ptr(), PyCapsule_GetName(capsule.ptr()));
  if (ptr == nullptr) throw py::error_already_set();
  return reinterpret_cast<F*>(ptr);
}

// SciPy's LAPACK, looked up once (the GIL held).
const Lapack& lapack() {
  static std::optional<Lapack> cached;
  if (!cached) {
    py::dict capi = py::module_::import("scipy.linalg.cython_lapack").attr("__pyx_capi__");
    cached = Lapack{lapack_function<dpbtrf_t>(capi, "dpbtrf"), lapack_function<dpbtrs_t>(capi, "dpbtrs"),
                    lapack_function<dpbsv_t>(capi, "dpbsv")};
  }
  return *cached;
}

// ---------------------------------------------------------------------------------------------- assembly

// A block stencil's view: blocks [Bb, Rb, m, S, d] and weights [Bw, Rw, m], leading axes 1 or full.
struct Stencil {
  const double* blocks;
  const double* weights;
  py::ssize_t bs[5], ws[3];  // strides in elements, 0 along broadcast axes
  py::ssize_t batch, rows, m, slots, d;
  int first;

  Stencil(const Strided& blk, const Strided& w, int first_, py::ssize_t batch_, py::ssize_t d_) : first(first_) {
    if (blk.ndim() != 5) throw py::value_error("blocks must be [B, rows, m, S, d]");
    if (w.ndim() != 3) throw py::value_error("weights must be [B, rows, m]");
    batch = batch_;
    rows = std::max(blk.shape(1), w.shape(1));
    m = blk.shape(2);
    slots = blk.shape(3);
    d = d_;
    if (blk.shape(4) != d) throw py::value_error("blocks' last axis must be d = " + std::to_string(d));
    if (w.shape(2) != m) throw py::value_error("weights must have m = " + std::to_string(m) + " components");
    for (int k = 0; k < 2; ++k) {
      const py::ssize_t want = k == 0 ? batch : rows;
      if (blk.shape(k) != 1 && blk.shape(k) != want) throw py::value_error("blocks' leading axes must be 1 or [B, rows]");
      if (w.shape(k) != 1 && w.shape(k) != want) throw py::value_error("weights' leading axes must be 1 or [B, rows]");
    }
    blocks = blk.data();
    weights = w.data();
    for (int k = 0; k < 5; ++k) bs[k] = blk.shape(k) == 1 ? 0 : blk.strides(k) / static_cast<py::ssize_t>(sizeof(double));
    for (int k = 0; k < 3; ++k) ws[k] = w.shape(k) == 1 ? 0 : w.strides(k) / static_cast<py::ssize_t>(sizeof(double));
  }

  // Component c of row t of sample b: its entry (s, j) is at [s * bs[3] + j * bs[4]].
  const double* block_row(py::ssize_t b, py::ssize_t t, py::ssize_t c) const {
    return blocks + b * bs[0] + t * bs[1] + c * bs[2];
  }
  double weight(py::ssize_t b, py::ssize_t t, py::ssize_t c) const { return weights[b * ws[0] + t * ws[1] + c * ws[2]]; }
};

// ab[b] += sum_t F_t^T diag(w_t) F_t (eq. 14), F_t the slots of row t whose knots t + first + s lie in 0..n-1.
void gauss_newton(Strided blocks, Strided weights, int first, py::array ab, int threads) {
  if (ab.ndim() != 3 || ab.shape(2) < 1) throw py::value_error("ab must be [B, n*d, u+1] with u + 1 >= 1");
  const py::ssize_t batch = ab.shape(0), size = ab.shape(1), u1 = ab.shape(2);
  const Stencil st(blocks, weights, first, batch, blocks.ndim() == 5 ? blocks.shape(4) : 0);
  const py::ssize_t d = st.d, m = st.m, slots = st.slots;
  if (d < 1 || size % d != 0) throw py::value_error("ab's second axis must be a multiple of d");
  if (u1 < slots * d) throw py::value_error("ab's band (u + 1 = " + std::to_string(u1) + ") is narrower than S*d");
  double* out = output(ab, {batch, size, u1}, "ab");
  const py::ssize_t n = size / d;
  parallel_for(batch, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
    Eigen::MatrixXd f(m, slots * d), fw(m, slots * d), prod(slots * d, slots * d);
    for (py::ssize_t b = begin; b < end; ++b) {
      double* band = out + b * size * u1;
      for (py::ssize_t t = 0; t < st.rows; ++t) {
        const py::ssize_t s0 = std::max<py::ssize_t>(0, -first - t), s1 = std::min<py::ssize_t>(slots, n - first - t);
        if (s0 >= s1) continue;
        const py::ssize_t width = (s1 - s0) * d;
        bool any = false;
        for (py::ssize_t c = 0; c < m; ++c) {
          const double w = st.weight(b, t, c);
          any = any || w != 0.0;
          const double* row = st.block_row(b, t, c);
          for (py::ssize_t s = s0; s < s1; ++s)
            for (py::ssize_t j = 0; j < d; ++j) {
              const double x = row[s * st.bs[3] + j * st.bs[4]];
              f(c, (s - s0) * d + j) = x;
              fw(c, (s - s0) * d + j) = x * w;
            }
        }
        if (!any) continue;
        prod.topLeftCorner(width, width).noalias() = f.leftCols(width).transpose() * fw.leftCols(width);
        const py::ssize_t k0 = t + first + s0;  // the knot of the first slot kept
        for (py::ssize_t col = 0; col < width; ++col) {
          double* column = band + (k0 * d + col) * u1;
          for (py::ssize_t row = col; row < width; ++row) column[row - col] += prod(row, col);
        }
      }
    }
  });
}

// grad[b, k] += sum over rows t and slots s with t + first + s = k of F_t[:, s]^T c_t.
void gradient(Strided blocks, Strided coeff, int first, py::array grad, int threads) {
  if (grad.ndim() != 3) throw py::value_error("grad must be [B, n, d]");
  const py::ssize_t batch = grad.shape(0), n = grad.shape(1), d = grad.shape(2);
  const Stencil st(blocks, coeff, first, batch, d);
  double* out = output(grad, {batch, n, d}, "grad");
  parallel_for(batch, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
    for (py::ssize_t b = begin; b < end; ++b)
      for (py::ssize_t t = 0; t < st.rows; ++t) {
        const py::ssize_t s0 = std::max<py::ssize_t>(0, -first - t), s1 = std::min<py::ssize_t>(st.slots, n - first - t);
        for (py::ssize_t c = 0; c < st.m; ++c) {
          const double w = st.weight(b, t, c);
          if (w == 0.0) continue;
          const double* row = st.block_row(b, t, c);
          for (py::ssize_t s = s0; s < s1; ++s) {
            double* g = out + (b * n + t + first + s) * d;
            for (py::ssize_t j = 0; j < d; ++j) g[j] += row[s * st.bs[3] + j * st.bs[4]] * w;
          }
        }
      }
  });
}

// ---------------------------------------------------------------------------------------------- solves

// y = H x for one matrix in band storage [size, u1] (the order of bandprec.band.matvec's sums).
void band_matvec(const double* band, py::ssize_t size, py::ssize_t u1, const double* x, double* y) {
  for (py::ssize_t j = 0; j < size; ++j) y[j] = band[j * u1] * x[j];
  for (py::ssize_t r = 1; r < std::min(u1, size); ++r)
    for (py::ssize_t j = 0; j < size - r; ++j) {
      const double a = band[j * u1 + r];
      y[j + r] += a * x[j];
      y[j] += a * x[j + r];
    }
}

struct Bands {
  const double* data;
  py::ssize_t batch, size, u1;

  explicit Bands(const Array& ab) {
    if (ab.ndim() != 3 || ab.shape(2) < 1) throw py::value_error("ab must be [B, N, u+1] with u + 1 >= 1");
    data = ab.data();
    batch = ab.shape(0);
    size = ab.shape(1);
    u1 = ab.shape(2);
  }
  const double* operator[](py::ssize_t b) const { return data + b * size * u1; }
};

void matvec(Array ab, Array x, py::array out, int threads) {
  const Bands h(ab);
  check_shape(x, {h.batch, h.size}, "x");
  double* y = output(out, {h.batch, h.size}, "out");
  const double* px = x.data();
  if (y < px + h.batch * h.size && px < y + h.batch * h.size) throw py::value_error("out must not overlap x");
  parallel_for(h.batch, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
    for (py::ssize_t b = begin; b < end; ++b) band_matvec(h[b], h.size, h.u1, px + b * h.size, y + b * h.size);
  });
}

// x_b = (H_b + damping I)^-1 rhs_b by dpbsv; info[b] is LAPACK's (> 0: not positive definite).
void solve(Array ab, Array rhs, double damping, py::array out, py::array info, int threads) {
  const Bands h(ab);
  check_shape(rhs, {h.batch, h.size}, "rhs");
  double* x = output(out, {h.batch, h.size}, "out");
  if (!py::isinstance<py::array_t<int32_t>>(info) || !info.writeable() || !(info.flags() & py::array::c_style) ||
      info.ndim() != 1 || info.shape(0) != h.batch)
    throw py::value_error("info must be a writeable C-contiguous int32 array [B]");
  auto* flags = static_cast<int32_t*>(info.mutable_data());
  const Lapack& la = lapack();
  const double* prhs = rhs.data();
  parallel_for(h.batch, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
    std::vector<double> work(h.size * h.u1);
    for (py::ssize_t b = begin; b < end; ++b) {
      std::memcpy(work.data(), h[b], sizeof(double) * work.size());
      if (damping != 0.0)
        for (py::ssize_t j = 0; j < h.size; ++j) work[j * h.u1] += damping;
      std::memcpy(x + b * h.size, prhs + b * h.size, sizeof(double) * h.size);
      char uplo = 'L';
      int n = static_cast<int>(h.size), kd = static_cast<int>(h.u1 - 1), nrhs = 1, ldab = static_cast<int>(h.u1),
          ldb = n, result = 0;
      la.dpbsv(&uplo, &n, &kd, &nrhs, work.data(), &ldab, x + b * h.size, &ldb, &result);
      flags[b] = result;
    }
  });
}

// ---------------------------------------------------------------------------------------------- trust region

double dot(const double* a, const double* b, py::ssize_t n) {
  double s = 0.0;
  for (py::ssize_t i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}

// A = H + U U^T for one sample (bandprec/trust_region.py's _System): factor A + lambda I, solve with it.
class System {
 public:
  System(const double* band, py::ssize_t size, py::ssize_t u1, const Eigen::MatrixXd* u, const Lapack& la)
      : band_(band), size_(size), u1_(u1), u_(u), la_(la), factor_(size * u1), trial_(size * u1), scratch_(size),
        scratch2_(size) {
    double diag = 0.0, off = 0.0;
    for (py::ssize_t j = 0; j < size; ++j) {
      diag += band[j * u1] * band[j * u1];
      for (py::ssize_t r = 1; r < u1; ++r) off += band[j * u1 + r] * band[j * u1 + r];
    }
    norm_bound = std::sqrt(diag + 2.0 * off);  // ||H|| <= ||H||_F
    if (u_ != nullptr) norm_bound += u_->squaredNorm();  // ||U U^T|| <= ||U||_F^2
  }

  double norm_bound;

  // A failed factorization keeps the last good one (and its damping), as the Python reference does.
  bool factor(double damping) {
    std::memcpy(trial_.data(), band_, sizeof(double) * trial_.size());
    for (py::ssize_t j = 0; j < size_; ++j) trial_[j * u1_] += damping;
    char uplo = 'L';
    int n = static_cast<int>(size_), kd = static_cast<int>(u1_ - 1), ldab = static_cast<int>(u1_), info = 0;
    la_.dpbtrf(&uplo, &n, &kd, trial_.data(), &ldab, &info);
    if (info != 0) return false;
    factor_.swap(trial_);
    damping_ = damping;
    if (u_ != nullptr) {  // (K + U U^T)^-1 = K^-1 - K^-1 U (I + U^T K^-1 U)^-1 U^T K^-1, K = H + lambda I
      z_ = *u_;
      band_solve(z_.data(), static_cast<int>(z_.cols()));
      Eigen::MatrixXd small = Eigen::MatrixXd::Identity(u_->cols(), u_->cols()) + u_->transpose() * z_;
      llt_.compute(0.5 * (small + small.transpose()));
      if (llt_.info() != Eigen::Success)
        throw std::invalid_argument("the low-rank curvature's Woodbury matrix I + U^T (H + lambda I)^-1 U is not positive "
                                    "definite (non-finite entries?)");
    }
    return true;
  }

  // x = (A + lambda I)^-1 rhs with the last factored lambda (Woodbury and one step of iterative refinement).
  void solve(const double* rhs, double* x) {
    if (u_ == nullptr) {
      std::memcpy(x, rhs, sizeof(double) * size_);
      band_solve(x, 1);
      return;
    }
    woodbury(rhs, x);
    apply(x, scratch_.data());
    for (py::ssize_t i = 0; i < size_; ++i) scratch_[i] = rhs[i] - scratch_[i];
    woodbury(scratch_.data(), scratch2_.data());
    for (py::ssize_t i = 0; i < size_; ++i) x[i] += scratch2_[i];
  }

  // s^T A s (no damping).
  double quadratic(const double* s) {
    band_matvec(band_, size_, u1_, s, scratch_.data());
    double value = dot(s, scratch_.data(), size_);
    if (u_ != nullptr) value += (u_->transpose() * Eigen::Map<const Eigen::VectorXd>(s, size_)).squaredNorm();
    return value;
  }

 private:
  const double* band_;
  py::ssize_t size_, u1_;
  const Eigen::MatrixXd* u_;
  const Lapack& la_;
  std::vector<double> factor_, trial_, scratch_, scratch2_;
  double damping_ = 0.0;
  Eigen::MatrixXd z_;
  Eigen::LLT<Eigen::MatrixXd> llt_;

  void band_solve(double* x, int nrhs) {
    char uplo = 'L';
    int n = static_cast<int>(size_), kd = static_cast<int>(u1_ - 1), ldab = static_cast<int>(u1_), ldb = n, info = 0;
    la_.dpbtrs(&uplo, &n, &kd, &nrhs, factor_.data(), &ldab, x, &ldb, &info);
  }

  void woodbury(const double* rhs, double* x) {
    std::memcpy(x, rhs, sizeof(double) * size_);
    band_solve(x, 1);
    Eigen::Map<Eigen::VectorXd> xv(x, size_);
    xv -= z_ * llt_.solve(u_->transpose() * xv);
  }

  void apply(const double* x, double* y) {  // (H + lambda I + U U^T) x
    band_matvec(band_, size_, u1_, x, y);
    Eigen::Map<Eigen::VectorXd> yv(y, size_);
    Eigen::Map<const Eigen::VectorXd> xv(x, size_);
    yv += damping_ * xv + *u_ * (u_->transpose() * xv);
  }
};

double between(double lo, double hi) { return lo > 0 ? std::sqrt(lo * hi) : 1e-4 * hi; }

// The Moré-Sorensen iteration of bandprec/trust_region.py's _step, for one sample: s and lambda.
double trust_step(System& sys, const double* g, double* s, py::ssize_t size, double radius, double lam_min,
                  double tolerance, int max_iterations) {
  const double gnorm = std::sqrt(dot(g, g, size));
  if (gnorm == 0.0) {
    std::fill(s, s + size, 0.0);
    return lam_min;
  }
  std::vector<double> w(size);
  const double target = radius * (1.0 - 0.5 * tolerance);
  double hi = std::max(lam_min, gnorm / target);
  double lo = std::max(lam_min, gnorm / radius - sys.norm_bound);
  double lam = lam_min;
  for (int it = 0; it < max_iterations; ++it) {
    if (!sys.factor(lam)) {
      lo = std::max(lo, lam);
      lam = between(lo, hi);
      continue;
    }
    sys.solve(g, s);
    const double ns = std::sqrt(dot(s, s, size));
    if (ns <= radius) {
      if (lam == lam_min || ns >= (1.0 - tolerance) * radius) return lam;
      hi = std::min(hi, lam);
    } else {
      lo = std::max(lo, lam);
    }
    sys.solve(s, w.data());
    const double next = lam + ns * ns / dot(s, w.data(), size) * (ns - target) / target;  // IEEE: inf/NaN bisect
    lam = (lo < next && next < hi) ? next : between(lo, hi);
    if (hi - lo <= 1e-12 * hi) break;
  }
  sys.factor(hi);  // ||s(hi)|| <= ||g||/hi <= target: inside
  sys.solve(g, s);
  const double ns = std::sqrt(dot(s, s, size));
  if (ns > radius)
    for (py::ssize_t i = 0; i < size; ++i) s[i] *= radius / ns;
  return hi;
}

void trust_region_steps(Array ab, Array rhs, Array radius, double min_damping, double tolerance, int max_iterations,
                        py::list low_rank, py::array steps, py::array damping, py::array curvature, int threads) {
  const Bands h(ab);
  check_shape(rhs, {h.batch, h.size}, "rhs");
  check_shape(radius, {h.batch}, "radius");
  if (static_cast<py::ssize_t>(low_rank.size()) != h.batch) throw py::value_error("low_rank must hold one entry per sample");
  double* s_out = output(steps, {h.batch, h.size}, "steps");
  double* lam_out = output(damping, {h.batch}, "damping");
  double* curv_out = output(curvature, {h.batch}, "curvature");
  std::vector<std::optional<Eigen::MatrixXd>> us(h.batch);
  for (py::ssize_t b = 0; b < h.batch; ++b) {
    if (low_rank[b].is_none()) continue;
    Array u = low_rank[b].cast<Array>();
    if (u.ndim() != 2 || u.shape(0) != h.size)
      throw py::value_error("low_rank[" + std::to_string(b) + "] must be [N, r] with N = " + std::to_string(h.size));
    if (u.shape(1) == 0) continue;
    us[b] = Eigen::Map<const RowMatrix>(u.data(), u.shape(0), u.shape(1));
  }
  const Lapack& la = lapack();
  const double *pg = rhs.data(), *pr = radius.data();
  parallel_for(h.batch, threads, [&](py::ssize_t, py::ssize_t begin, py::ssize_t end) {
    for (py::ssize_t b = begin; b < end; ++b) {
      System sys(h[b], h.size, h.u1, us[b] ? &*us[b] : nullptr, la);
      double* s = s_out + b * h.size;
      lam_out[b] = trust_step(sys, pg + b * h.size, s, h.size, pr[b], min_damping, tolerance, max_iterations);
      curv_out[b] = sys.quadratic(s);
    }
  }, 1);  // samples take 1 to 30 factorizations: one at a time to whichever thread is free
}

}  // namespace

void bind_band(py::module_& m) {
  m.def("gauss_newton", &gauss_newton, py::arg("blocks"), py::arg("weights"), py::arg("first"), py::arg("ab"),
        py::arg("threads"));
  m.def("gradient", &gradient, py::arg("blocks"), py::arg("coeff"), py::arg("first"), py::arg("grad"),
        py::arg("threads"));
  m.def("matvec", &matvec, py::arg("ab"), py::arg("x"), py::arg("out"), py::arg("threads"));
  m.def("solve", &solve, py::arg("ab"), py::arg("rhs"), py::arg("damping"), py::arg("out"), py::arg("info"),
        py::arg("threads"));
  m.def("trust_region_steps", &trust_region_steps, py::arg("ab"), py::arg("rhs"), py::arg("radius"),
        py::arg("min_damping"), py::arg("tolerance"), py::arg("max_iterations"), py::arg("low_rank"), py::arg("steps"),
        py::arg("damping"), py::arg("curvature"), py::arg("threads"));
}

}  // namespace bandprec
