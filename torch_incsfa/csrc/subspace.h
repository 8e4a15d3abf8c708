// CCIPCA's frame and its subspace statistics (subspace.py): when a re-orthonormalisation
// is due, the frame rows a component starts from, the running second moments in the
// frame and their carry into a moved frame, and IncSFA's slow directions in it. One of the
// headers of the translation unit stream.cpp (see there).
#pragma once

#include "common.h"
#include "orthonormalize.h"
#include "records.h"

namespace {

constexpr double kUnrecordedRatio = 100.0;  // subspace.UNRECORDED_RATIO
// hyper.ROUNDING_ULPS: a part of a centred sample new against the frame starts a
// component only above this many eps of the running mean's norm.
constexpr double kRoundingUlps = 16;
constexpr double kCollapseUlps = 4096;  // subspace.COLLAPSE_ULPS

// subspace.early_reframe.
inline bool early_reframe(int64_t count, int64_t K, int64_t every) {
  if (count < K || count >= every || count % K != 0) return false;
  const int64_t multiple = count / K;
  return (multiple & (multiple - 1)) == 0;
}

// functional.reframe_due: whether this sample re-orthonormalises (started: how many
// components have started, a prefix). Without subspace statistics every
// orthonormalize_every samples once all have started; with them from the first start on
// (the started ones among themselves), also at doubling frame counts before that, and at
// once for a state with started components but no frame (saved by an earlier version).
inline bool reframe_due(const CCIPCAHyper& h, int64_t n, int64_t started, bool framed,
                        int64_t count, int64_t K) {
  if (!h.orthonormalize_every) return false;
  const int64_t every = *h.orthonormalize_every;
  if (!h.track_subspace) return started == K && n % every == 0;
  if (started == 0) return false;
  return n % every == 0 || !framed || early_reframe(count, K, every);
}

// How many components have started: they start in order, so the started ones are a
// prefix.
inline int64_t started_of(const int64_t* counts, int64_t K) {
  int64_t started = 0;
  while (started < K && counts[started] > 0) ++started;
  return started;
}

// ------------------------------------------------------------------------------------
// The subspace statistics (subspace.py): K x K running second moments in an orthonormal
// frame F (K, I) of CCIPCA's subspace, carried into the new frame at every
// re-orthonormalisation. The moments are held in float64 whatever the statistics dtype T
// (subspace.MOMENTS_DTYPE: a float32 running average of 200,000 one-hot samples drifts
// by more than the gaps between the slowest eigenvalues of a large maze), and the K x K
// linear algebra goes through ATen in float64, as the Python reference does.
// ------------------------------------------------------------------------------------

// subspace.accumulate: S = w_old S + w_new mean_b p_b p_b^T for the B rows of P (B, K),
// on the whole matrix (K ~ 40 rows of whole vectors vectorise better than a triangle).
// (c p_i) p_j and (c p_j) p_i may round apart: mirror() copies the upper triangle over
// the lower one before anything reads the matrix and at the end of a call, so the state
// is symmetric and does not depend on how a stream is cut into calls.
template <typename T>
void accumulate_outer(double* __restrict S, int64_t K, const T* __restrict P, int64_t B,
                      double w_old, double w_new) {
  const double c = w_new / double(B);
  for (int64_t i = 0; i < K; ++i) {
    double* __restrict row = S + i * K;
    const double pi = c * double(P[i]);
#pragma omp simd
    for (int64_t j = 0; j < K; ++j) row[j] = w_old * row[j] + pi * double(P[j]);
    for (int64_t b = 1; b < B; ++b) {
      const T* __restrict p = P + b * K;
      const double qi = c * double(p[i]);
#pragma omp simd
      for (int64_t j = 0; j < K; ++j) row[j] += qi * double(p[j]);
    }
  }
}

template <typename T>
void mirror(T* S, int64_t K) {
  for (int64_t i = 0; i < K; ++i) {
    for (int64_t j = i + 1; j < K; ++j) S[j * K + i] = S[i * K + j];
  }
}

template <typename T>
at::Tensor double_copy(const T* data, int64_t rows, int64_t cols) {
  return wrap(const_cast<T*>(data), rows, cols).to(at::kDouble);
}

template <typename T>
void store(const at::Tensor& src, T* dst) {
  at::Tensor value = src.to(c10::CppTypeToScalarType<T>::value).contiguous();
  std::copy(value.data_ptr<T>(), value.data_ptr<T>() + value.numel(), dst);
}

// What a sample's re-orthonormalisation did (ccipca.Reframe): whether there was one,
// and the change of frame coordinates it made (null on the first frame and without
// subspace statistics), for the statistics of an owning layer to follow.
template <typename T>
struct Reframe {
  bool done = false;
  const T* change = nullptr;  // (K, K)
};

// subspace.rescale_unrecorded: each row of the change (layer dtype) scaled so that the
// carried covariance holds, along each new frame direction, CCIPCA's estimate of the
// variance the old frame could not record: s_j = sqrt(1 + (1 - r_j) lambda_j / c_j).
template <typename T>
at::Tensor rescale_unrecorded(const at::Tensor& change, const at::Tensor& covariance,
                              const at::Tensor& eigenvalues) {
  const at::Tensor t = change.to(at::kDouble);
  const double rounding = double(change.size(0)) * std::numeric_limits<T>::epsilon();
  at::Tensor unrecorded = (1 - (t * t).sum(1)).clamp_min(0);
  unrecorded = at::where(unrecorded > rounding, unrecorded, at::zeros_like(unrecorded));
  const at::Tensor carried = (at::mm(t, covariance) * t).sum(1);
  const at::Tensor recorded = carried > rounding * std::max(carried.max().item<double>(), 0.0);
  const at::Tensor ratio =
      unrecorded * eigenvalues.reshape({-1}).to(at::kDouble) / carried.clamp_min(kTiny);
  const at::Tensor scale = at::where(recorded & (ratio > kUnrecordedRatio), (1 + ratio).sqrt(),
                                     at::ones_like(carried));
  return (scale.unsqueeze(1) * t).to(change.scalar_type());
}

// The frame statistics of one CCIPCA layer, in place on its buffers, and the
// re-orthonormalisations that move the frame: the part of CCIPCA._finish_step every loop
// shares, whatever the layout of its vectors.
template <typename T>
struct Frame {
  CCIPCAHyper h;
  T* F;             // (K, I) orthonormal rows, contiguous
  double* covariance;  // (K, K), float64 (subspace.MOMENTS_DTYPE)
  int64_t* count;   // samples averaged into it
  int64_t K, I;
  bool framed;      // a frame has been set (its rows are non-zero)
  bool rayleigh_ritz, track;

  // The frame's rows again, padded to whole 64-byte lines on an aligned base, for the
  // per-sample coordinates (as AlignedRows does for the vectors); zero beyond I.
  at::Tensor padded_storage;
  T* padded;
  int64_t pld;

  // The re-orthonormalisation's scratch, and the change of coordinates it leaves.
  std::vector<T> units_, coef_;
  std::vector<T> directions_;   // anchor(): the unit vectors before re-orthonormalising
  std::vector<double> fraction_;  // anchor(): their new fractions (orthonormalize_rows)
  std::vector<char> replaced_;    // anchor(): the rows keep_shown_directions took
  AlignedVector<T> change_;  // a BLAS operand (carry)
  AlignedVector<T> fresh_;   // start(): the new direction
  std::vector<T> mean_;      // add(): the mean of the step's coordinates
  Amnesia<double> moment_weights_;  // add(): the statistic's weights, in float64

  Frame(CCIPCAState& s, const CCIPCAHyper& hyper)
      : h(hyper), F(s.frame.data_ptr<T>()), covariance(s.frame_covariance.data_ptr<double>()),
        count(s.frame_count.data_ptr<int64_t>()), K(s.frame.size(0)), I(s.frame.size(1)),
        rayleigh_ritz(h.rayleigh_ritz), track(h.track_subspace), pld((I + 15) / 16 * 16),
        units_(h.orthonormalize_every ? size_t(K * I) : 0), coef_(size_t(K)),
        change_(size_t(K * K)), moment_weights_(amnesia_of<double>(h)) {
    framed = track && K > 0 && dot(F, F, I) > T(0);
    padded_storage = at::zeros({track ? K : 1, pld}, s.frame.options());
    padded = padded_storage.data_ptr<T>();
    if (framed) repad();
  }

  void repad() {
    for (int64_t j = 0; j < K; ++j) std::copy(F + j * I, F + (j + 1) * I, padded + j * pld);
  }

  // The end of a call: the buffer holds the whole symmetric matrix.
  void finish() { mirror(covariance, K); }

  // Whether the frame certainly stays at sample n: it is set (which implies every
  // component has started) and no re-orthonormalisation is due. The single-stream loops
  // then take the sample's frame coordinates in their CCIPCA passes.
  bool stays(int64_t n) const { return framed && !reframe_due(h, n, K, true, *count, K); }

  // The re-orthonormalisation of sample n, if due, of the vectors V (K rows ld apart,
  // zero beyond I; counts: theirs) in place; norms (K) follow V.
  Reframe<T> step(int64_t n, T* V, int64_t ld, const int64_t* counts, T* norms) {
    const int64_t started = started_of(counts, K);
    if (!reframe_due(h, n, started, framed, *count, K)) return {};
    const bool has_change = anchor(V, ld, norms, started);
    return Reframe<T>{true, has_change ? change_.data() : nullptr};
  }

  // functional.start_frame_row with ccipca_rules.new_direction: the first component not
  // started yet (if any) begins with what of u (ld = pld apart, zero beyond I) is new
  // against the frame (classical Gram-Schmidt, twice), if that is more than tol of |u|
  // (rr = |u|^2) and more than kRoundingUlps eps of |mean| (mean_sq = |mean|^2: the
  // rounding of the centring), and its unit vector becomes the frame's next row.
  // Returns the component that started, or -1.
  int64_t start(T* V, int64_t ld, int64_t* counts, T* norms, const T* u, T rr, T tol,
                T mean_sq, int64_t n) {
    const int64_t m = started_of(counts, K);
    if (!track || m == K) return -1;
    fresh_.assign(u, u + pld);
    T* __restrict q = fresh_.data();
    coef_.resize(size_t(K));
    for (int pass = 0; pass < 2; ++pass) project_out(q, padded, m, pld, pld, coef_.data());
    const T rounding = T(kRoundingUlps) * std::numeric_limits<T>::epsilon();
    const T floor = std::max(tol * tol * rr, rounding * rounding * mean_sq);
    if (!(sumsq(q, pld) > floor)) return -1;
    T* v = V + m * ld;
    std::copy(q, q + pld, v);
    std::fill(v + pld, v + ld, T(0));
    counts[m] = 1;
    norms[m] = std::sqrt(sumsq(v, ld));
    const T inv = T(1) / std::max(norms[m], T(kTiny));
    for (int64_t i = 0; i < I; ++i) F[m * I + i] = padded[m * pld + i] = v[i] * inv;
    // The first row: the n - 1 samples before were all the mean's point; counted as
    // the statistic's samples (functional.start_frame_row).
    if (!framed) *count = n - 1;
    framed = true;
    return m;
  }

  // F u (and F d, if d): the coordinates of padded (ld >= pld, zero beyond I) vectors in
  // the frame, which stays fixed between re-orthonormalisations (CCIPCA._finish_step,
  // IncSFA._learn_derivatives); one pass over each row for both.
  void coordinates(const T* __restrict u, const T* __restrict d, T* __restrict pu,
                   T* __restrict pd) const {
    for (int64_t j = 0; j < K; ++j) {
      const T* __restrict f = padded + j * pld;
      pu[j] = dot(f, u, pld);
      if (d != nullptr) pd[j] = dot(f, d, pld);
    }
  }

  // F^T of B rows ld apart, into (B, K): one GEMM (the parallel-stream loop).
  void coordinates(const T* rows, int64_t B, int64_t ld, T* out) const {
    at::Tensor dst = wrap(out, B, K);
    BlasThreads threads(double(B) * K * I);
    at::mm_out(dst, wrap(const_cast<T*>(rows), B, I, ld), wrap(F, K, I).t());
  }

  // One re-orthonormalisation of V (K rows, ld apart, zero beyond I) in place, then
  // reframe() if the statistics are tracked; norms (K) follow V. Returns whether change_
  // holds a change of frame coordinates.
  bool anchor(T* V, int64_t ld, T* norms, int64_t started) {
    // With subspace statistics only the started rows (the others are zero).
    const int64_t rows = track ? started : K;
    fraction_.assign(size_t(K), 1.0);
    replaced_.assign(size_t(K), 0);
    if (track && framed) {
      directions_.resize(size_t(rows * I));
      for (int64_t j = 0; j < rows; ++j) {
        const T* v = V + j * ld;
        const T inv = T(1) / std::max(std::sqrt(sumsq(v, I)), T(kTiny));
        for (int64_t i = 0; i < I; ++i) directions_[j * I + i] = v[i] * inv;
      }
    }
    orthonormalize_rows(V, rows, I, ld, units_.data(), coef_.data(), fraction_.data());
    if (!track) {
      row_norms(V, K, ld, norms, ld);
      return false;
    }
    if (framed) keep_shown_directions(V, ld, rows);
    return reframe(V, ld, norms, change_.data(), started);
  }

  // subspace.keep_shown_directions on the rows of V (orthogonal, lengths kept) before
  // the frame F moves: from the first row whose new fraction is below kCollapseUlps eps,
  // each row again in order, from its unit vector (directions_) or, if that is in the
  // span of the rows before it, from the row of F they cover least; replaced_ marks those.
  void keep_shown_directions(T* V, int64_t ld, int64_t rows) {
    const double floor = kCollapseUlps * std::numeric_limits<T>::epsilon();
    int64_t first = 0;
    while (first < rows && !(fraction_[first] < floor)) ++first;
    if (first == rows) return;
    // units_: the unit rows so far (the orthonormal basis the later rows are made against).
    std::vector<T> length(static_cast<size_t>(rows)), q(static_cast<size_t>(I));
    for (int64_t j = 0; j < rows; ++j) {
      const T* v = V + j * ld;
      length[j] = std::sqrt(sumsq(v, I));
      const T inv = T(1) / std::max(length[j], T(kTiny));
      for (int64_t i = 0; i < I; ++i) units_[j * I + i] = v[i] * inv;
    }
    for (int64_t j = first; j < rows; ++j) {
      std::copy(directions_.begin() + j * I, directions_.begin() + (j + 1) * I, q.begin());
      new_part(q.data(), j);
      if (std::sqrt(double(sumsq(q.data(), I))) < floor) {
        // The old frame's row the rows so far cover least (the direction the collapse
        // lost: not necessarily row j's own, which the earlier rows may have turned into).
        int64_t least = 0;
        double least_covered = 2;
        for (int64_t k = 0; k < rows; ++k) {
          double covered = 0;
          for (int64_t i = 0; i < j; ++i) {
            const double c = dot(units_.data() + i * I, F + k * I, I);
            covered += c * c;
          }
          if (covered < least_covered) least = k, least_covered = covered;
        }
        std::vector<T> old(F + least * I, F + (least + 1) * I);
        new_part(old.data(), j);
        if (std::sqrt(double(sumsq(old.data(), I))) >= floor) {
          q = old;
          replaced_[j] = 1;
        }
      }
      const T inv = T(1) / std::max(std::sqrt(sumsq(q.data(), I)), T(kTiny));
      T* v = V + j * ld;
      for (int64_t i = 0; i < I; ++i) {
        units_[j * I + i] = q[i] * inv;
        v[i] = units_[j * I + i] * length[j];
      }
    }
  }

  // linalg.new_part: q (I) minus its projections on the first `rows` rows of units_,
  // classical Gram-Schmidt twice.
  void new_part(T* q, int64_t rows) {
    for (int pass = 0; pass < 2; ++pass) project_out(q, units_.data(), rows, I, I, coef_.data());
  }

  // CCIPCA._finish_step's accumulation (subspace.accumulate_centred): the B samples'
  // frame coordinates P (B, K), centred by the mean of sample n, which moved by
  // rho = v_new / v_old times the mean of the centred samples (0: it did not).
  void add(const T* P, int64_t B, const Amnesia<T>& am, int64_t n) {
    double w_old, w_new;
    amnesic_weights(double(*count + 1), moment_weights_, &w_old, &w_new);
    T v_old = T(1), v_new = T(0);  // the mean's own weights, as the mean moved
    if (h.center) amnesic_weights(T(n), am, &v_old, &v_new);
    const double rho = v_old > T(0) ? double(v_new) / double(v_old) : 0.0;
    if (B == 1) {
      accumulate_outer(covariance, K, P, B, w_old, w_new + w_old * rho * rho);
    } else {
      accumulate_outer(covariance, K, P, B, w_old, w_new);
      mean_.assign(size_t(K), T(0));
      for (int64_t b = 0; b < B; ++b) {
        for (int64_t j = 0; j < K; ++j) mean_[j] += P[b * K + j];
      }
      for (int64_t j = 0; j < K; ++j) mean_[j] /= T(B);
      accumulate_outer(covariance, K, mean_.data(), 1, 1.0, w_old * rho * rho);
    }
    *count += 1;
  }

  // CCIPCA._reframe, after orthonormalize_rows has made the rows of V (ld apart, zero
  // beyond I) orthogonal with their norms kept. Moves the frame (and, with
  // rayleigh_ritz, V) and writes the change of coordinates into change (K, K); returns
  // whether there is one (false on the first frame). norms (K) is updated with V, summed
  // over the padded rows like the row_norms at the start of a call (bit-identical
  // whatever the cut of a stream into calls).
  bool reframe(T* V, int64_t ld, T* norms, T* change, int64_t started) {
    // Small products and a K x K eigensolver: single-threaded BLAS/LAPACK, as in the
    // loops (threads forked per call cost more than the work, on busy cores 100x more).
    BlasThreads threads(double(K) * K * I);
    const T tiny = T(kTiny);
    mirror(covariance, K);
    row_norms(V, K, ld, norms, ld);
    std::vector<T> inv(K);
    for (int64_t j = 0; j < K; ++j) inv[j] = T(1) / std::max(norms[j], tiny);
    at::Tensor rows = wrap(V, K, I, ld);
    bool has_change = false;
    at::Tensor cov_new;
    at::Tensor rotation;  // (K, K) double, rows: Ritz vectors in frame coordinates
    at::Tensor values;
    if (framed) {
      at::Tensor vf = at::mm(rows, wrap(F, K, I).t());  // (K, K) V F^T
      at::Tensor t = vf.to(at::kDouble) * wrap(inv.data(), K, 1).to(at::kDouble);  // Q F^T
      // The change in the statistics dtype (an owning layer carries its moments with
      // it), the moments carried in float64, like subspace.carry in the reference.
      at::Tensor t_stats = rescale_unrecorded<T>(t.to(c10::CppTypeToScalarType<T>::value),
                                              wrap(covariance, K, K), wrap(norms, K, 1));
      const at::Tensor t_moments = t_stats.to(at::kDouble);
      cov_new = at::mm(at::mm(t_moments, wrap(covariance, K, K)), t_moments.t());
      has_change = true;
      // A row taken from the old frame (keep_shown_directions) has its variance recorded:
      // that, not the collapsed vector's length, is its eigenvalue estimate.
      const double* cn = cov_new.data_ptr<double>();
      for (int64_t j = 0; j < K; ++j) {
        if (!replaced_.empty() && replaced_[j]) {
          const T value = std::max(T(cn[j * K + j]), tiny);
          T* v = V + j * ld;
          for (int64_t i = 0; i < I; ++i) v[i] *= value * inv[j];
          norms[j] = value;
          inv[j] = T(1) / value;
        }
      }
      if (rayleigh_ritz && started == K && *count >= K) {
        const at::Tensor sym = (cov_new + cov_new.t()) / 2;
        auto eig = at::linalg_eigh(sym);
        values = std::get<0>(eig).flip({0});
        rotation = std::get<1>(eig).flip({1}).t().contiguous();
        // subspace.ritz: each Ritz vector signed like the frame's row of its index.
        rotation = rotation * at::where(rotation.diagonal() < 0, -1.0, 1.0).unsqueeze(1);
        t_stats = at::mm(rotation.to(t_stats.scalar_type()), t_stats);
        cov_new = at::diag(values);
      }
      store(t_stats, change);
    }
    if (rotation.defined()) {
      // V' = diag(values) R diag(1/|v|) V and F = R diag(1/|v|) V: one product.
      at::Tensor r = rotation.to(c10::CppTypeToScalarType<T>::value) *
                     wrap(inv.data(), 1, K);  // R diag(1/|v|)
      at::Tensor q = at::mm(r, rows).contiguous();  // (K, I) the Ritz vectors
      const T* qd = q.data_ptr<T>();
      const double* vd = values.data_ptr<double>();
      for (int64_t j = 0; j < K; ++j) {
        const T value = std::max(T(vd[j]), tiny);
        std::copy(qd + j * I, qd + (j + 1) * I, F + j * I);
        T* v = V + j * ld;
        for (int64_t i = 0; i < I; ++i) v[i] = value * qd[j * I + i];
      }
      row_norms(V, K, ld, norms, ld);
    } else {
      for (int64_t j = 0; j < K; ++j) {
        const T* v = V + j * ld;
        T* f = F + j * I;
        for (int64_t i = 0; i < I; ++i) f[i] = v[i] * inv[j];
      }
    }
    if (cov_new.defined()) {
      store(cov_new, covariance);
    } else {
      std::fill(covariance, covariance + K * K, 0.0);
    }
    framed = true;
    repad();
    return has_change;
  }
};

// subspace.carry on a statistic of an owning layer (IncSFA's derivative covariance).
template <typename T>
void carry_in_place(double* S, int64_t K, const T* change) {
  BlasThreads threads(double(K) * K * K);
  const at::Tensor t = double_copy(change, K, K);
  store(at::mm(at::mm(t, wrap(S, K, K)), t.t()), S);
}

// IncSFA._solve_at (subspace.slow_directions): W (J, K) <- the slow directions of
// (C, dC), coefficients on the whitened coordinates z_j = (F u)_j / root_j; signs agree
// with the current W; slowness (J) <- their eigenvalues. False (nothing written) if
// C + eps I is not positive definite. Where C has fewer directions than K (eigenvalues
// at most linalg.sample_rank_tolerance: float64 moments of samples rounded in T, whose
// mean squared norm is raw_square), only its span is whitened and the directions
// beyond it are zero, slowness zero (see slow_directions).
template <typename T>
bool solve_slow(const double* C, const double* dC, int64_t K, int64_t J, double eps,
                double raw_square, const T* norms, T* W, T* slowness) {
  BlasThreads threads(double(K) * K * K);  // K x K LAPACK: one thread (see BlasThreads)
  at::Tensor c = double_copy(C, K, K);
  c = (c + c.t()) / 2;
  at::Tensor d = double_copy(dC, K, K);
  d = (d + d.t()) / 2;
  auto spectrum = at::linalg_eigh(c);  // ascending
  const at::Tensor& values = std::get<0>(spectrum);
  const double largest = values.abs().max().item<double>();
  const double sample_eps = double(std::numeric_limits<T>::epsilon());
  const double tolerance = std::max(largest * double(K) * std::numeric_limits<double>::epsilon(),
                                    double(K) * sample_eps * sample_eps * raw_square);
  at::Tensor present = values > tolerance;
  const int64_t rank = present.sum().item<int64_t>();
  at::Tensor directions, slowest;
  if (rank == K) {
    c = c + eps * at::eye(K, at::TensorOptions().dtype(at::kDouble));
    auto chol = at::linalg_cholesky_ex(c);
    if (std::get<1>(chol).item<int>() != 0) return false;
    at::Tensor factor = std::get<0>(chol);
    at::Tensor half = at::linalg_solve_triangular(factor, d, /*upper=*/false);
    at::Tensor whitened = at::linalg_solve_triangular(factor, half.t(), /*upper=*/false);
    auto eig = at::linalg_eigh((whitened + whitened.t()) / 2);
    at::Tensor lowest = std::get<1>(eig).narrow(1, 0, J);
    directions = at::linalg_solve_triangular(factor.t(), lowest, /*upper=*/true);
    slowest = std::get<0>(eig).narrow(0, 0, J);
  } else {
    if (rank == 0) return false;
    // Whiten in the span C has: U = V_r diag(lambda_r)^-1/2, then U^T D U.
    at::Tensor span = std::get<1>(spectrum).index({at::indexing::Slice(), present}) /
                      values.index({present}).sqrt();  // (K, r)
    at::Tensor whitened = at::mm(at::mm(span.t(), d), span);
    auto eig = at::linalg_eigh((whitened + whitened.t()) / 2);
    const int64_t found = std::min(J, rank);
    directions = at::zeros({K, J}, c.options());
    directions.narrow(1, 0, found).copy_(at::mm(span, std::get<1>(eig).narrow(1, 0, found)));
    slowest = at::zeros({J}, c.options());
    slowest.narrow(0, 0, found).copy_(std::get<0>(eig).narrow(0, 0, found));
  }
  std::vector<double> root(K);
  for (int64_t j = 0; j < K; ++j) root[j] = std::sqrt(std::max(double(norms[j]), eps));
  at::Tensor roots = at::from_blob(root.data(), {K}, at::TensorOptions().dtype(at::kDouble));
  at::Tensor reference = (double_copy(W, J, K) / roots).t();  // (K, J)
  at::Tensor agreement = (directions * at::mm(c, reference)).sum(0);
  directions = directions * at::where(agreement < 0, -1.0, 1.0);
  store((directions.t() * roots).contiguous(), W);
  store(slowest.contiguous(), slowness);
  return true;
}

}  // namespace
