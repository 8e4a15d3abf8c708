// IncSFA's slow-feature part of a time step (CIMCA, the derivative statistics, the slow
// solve at a re-orthonormalisation), shared by all IncSFA loops, and the loops of one
// stream and of F independent fields. One of the headers of the translation unit
// stream.cpp (see there).
#pragma once

#include <ATen/Parallel.h>

#include "ccipca.h"
#include "common.h"
#include "records.h"
#include "subspace.h"

namespace {

// The part of a CIMCA step both rules share: fresh (J, K) holds each row's Hebbian
// term C w_i on entry; row i then gets the lateral terms gamma (w_j' . w_i) w_j' of the
// rows j < i already updated in this step (sequential addition), the step
// w_i' = (1 - lr_i) w_i - lr_i (C w_i + lateral) and its normalisation; finally W = W'.
template <typename T>
void cimca_rows(T* __restrict W, int64_t J, int64_t K, const T* __restrict lr, T gamma,
                T* __restrict fresh) {
  const T tiny = T(kTiny);
  for (int64_t i = 0; i < J; ++i) {
    const T* __restrict w = W + i * K;
    T* __restrict out = fresh + i * K;
    for (int64_t j = 0; j < i; ++j) {
      const T g = gamma * dot(fresh + j * K, w, K);
      for (int64_t k = 0; k < K; ++k) out[k] += g * fresh[j * K + k];
    }
    T nn = T(0);
    for (int64_t k = 0; k < K; ++k) {
      const T value = (T(1) - lr[i]) * w[k] - lr[i] * out[k];
      out[k] = value;
      nn += value * value;
    }
    const T scale = T(1) / std::max(std::sqrt(nn), tiny);
    for (int64_t k = 0; k < K; ++k) out[k] *= scale;
  }
  std::copy(fresh, fresh + J * K, W);
}

// ------------------------------------------------------------------------------------
// IncSFA layer: the slow-feature part of a time step, shared by the single-stream and
// the parallel-stream loops (B = 1 is m <= 1 derivatives per step).
// ------------------------------------------------------------------------------------
// ccipca_batch_update for the one-component derivative CCIPCA (dimension K, m samples);
// for one sample, ccipca_update (the mean of one increment). coef: scratch.
template <typename T>
void derivative_batch(T* v, int64_t* count, int64_t K, const T* dz, int64_t m,
                      const Amnesia<T>& am, T init_tolerance, std::vector<T>& coef) {
  const T tiny = T(kTiny);
  if (*count > 0) {
    T w_old, w_new;
    amnesic_weights(T(*count + 1), am, &w_old, &w_new);
    const T norm = std::max(std::sqrt(dot(v, v, K)), tiny);
    coef.resize(size_t(m));
    for (int64_t b = 0; b < m; ++b) coef[b] = w_new * (dot(dz + b * K, v, K) / norm);
    for (int64_t k = 0; k < K; ++k) {
      T acc = T(0);
      for (int64_t b = 0; b < m; ++b) acc += coef[b] * dz[b * K + k];
      v[k] = w_old * v[k] + acc / T(m);
    }
    *count += 1;
    return;
  }
  for (int64_t b = 0; b < m; ++b) {
    const T rr = dot(dz + b * K, dz + b * K, K);
    if (rr > init_tolerance * init_tolerance * rr) {
      std::copy(dz + b * K, dz + (b + 1) * K, v);
      *count += 1;
      return;
    }
  }
}

// cimca_batch_update in place on W (J, K) with the batch covariance of dz (m, K); for
// one derivative, cimca_update (the same products: dividing by m = 1 is exact).
template <typename T>
void cimca_batch(T* W, int64_t J, int64_t K, const T* dz, int64_t m, const T* lr, T gamma,
                 std::vector<T>& work) {
  work.resize(size_t(J * K + J * m));
  T* fresh = work.data();       // (J, K) C w_i, then the updated rows
  T* proj = fresh + J * K;      // (J, m) w_i . dz_b
  for (int64_t i = 0; i < J; ++i) {
    for (int64_t b = 0; b < m; ++b) proj[i * m + b] = dot(W + i * K, dz + b * K, K);
    for (int64_t k = 0; k < K; ++k) {
      T acc = T(0);
      for (int64_t b = 0; b < m; ++b) acc += proj[i * m + b] * dz[b * K + k];
      fresh[i * K + k] = acc / T(m);
    }
  }
  cimca_rows(W, J, K, lr, gamma, fresh);
}

// The size of m derivatives dz (m, K) in CIMCA's rate cap: the Frobenius norm of their
// mean outer product (1/m) dz^T dz (>= its largest eigenvalue), via the smaller of the
// two Gram matrices (both have the same Frobenius norm). For one derivative it is |dz|^2,
// taken directly (no product to form at every step of one stream).
template <typename T>
T derivative_size(const T* dz, int64_t m, int64_t K, AlignedVector<T>& scratch) {
  if (m == 1) return dot(dz, dz, K);
  const int64_t n = std::min(m, K);
  scratch.resize(size_t(n * n));
  at::Tensor gram = wrap(scratch.data(), n, n);
  at::Tensor d = wrap(const_cast<T*>(dz), m, K);
  BlasThreads threads(double(n) * n * std::max(m, K));
  if (m <= K) {
    at::mm_out(gram, d, d.t());
  } else {
    at::mm_out(gram, d.t(), d);
  }
  return std::sqrt(sumsq(scratch.data(), n * n)) / T(m);
}

// CCIPCA.whitening_scale of the vectors' norms: S u = scale * (V u) without forming S.
template <typename T>
void whitening_scale(const T* norms, int64_t K, T eps, T* scale) {
  const T tiny = T(kTiny);
  for (int64_t j = 0; j < K; ++j) {
    scale[j] = T(1) / (std::max(norms[j], tiny) * std::sqrt(std::max(norms[j], eps)));
  }
}

// The slow-feature part of one time step (IncSFA._follow_frame, _learn_derivatives,
// _solve_at) on the buffers of an IncSFA layer, after its whitening's step.
template <typename T>
struct SlowFeatures {
  const IncSFAHyper& h;
  const Amnesia<T>& am;
  int64_t K, J;
  T eps, tol;
  T* W;
  T* slow;
  T* dv;
  int64_t* dcnt;
  double* dcov;  // float64 (subspace.MOMENTS_DTYPE)
  int64_t* dcov_count;
  const T* mean;  // the whitening's running mean (I): the samples' scale at a solve
  int64_t I;
  const T* lr0;
  int64_t dn, nder;
  T dnorm;
  std::vector<T> lr, coef, work;
  AlignedVector<T> dz, gwork;  // BLAS operands (derivative_size)
  Amnesia<double> moment_weights;  // dcov's weights, in float64

  SlowFeatures(IncSFAState& s, const IncSFAHyper& hyper, const Amnesia<T>& a,
               const at::Tensor& base_lr)
      : h(hyper), am(a), K(s.whitening.vectors.size(0)), J(s.mca_weights.size(0)),
        eps(T(h.whitening.eps)), tol(T(h.whitening.init_tolerance)),
        W(s.mca_weights.data_ptr<T>()), slow(s.running_slowness.data_ptr<T>()),
        dv(s.derivative_pca.vectors.data_ptr<T>()),
        dcnt(s.derivative_pca.counts.data_ptr<int64_t>()),
        dcov(s.derivative_covariance.data_ptr<double>()),
        dcov_count(s.derivative_count.data_ptr<int64_t>()),
        mean(s.whitening.running_mean.data_ptr<T>()), I(s.whitening.running_mean.size(0)),
        lr0(base_lr.data_ptr<T>()),
        dn(s.derivative_pca.n_samples.item<int64_t>()), nder(s.n_derivatives.item<int64_t>()),
        lr(size_t(J)), moment_weights(amnesia_of<double>(h.whitening)) {
    dnorm = std::sqrt(dot(dv, dv, K));
  }

  void store(IncSFAState& s) const {
    s.derivative_pca.n_samples.fill_(dn);
    s.n_derivatives.fill_(nder);
    mirror(dcov, K);  // see accumulate_outer
  }

  // One time step, after the whitening's CCIPCA step and frame statistics: follow a
  // moved frame, scale (K) <- the whitening scale of the new vectors (norms), learn
  // from the m streams' derivatives of this step (m = 0: none; rule 'cimca' from
  // dproj (m, K) = V' d, rule 'eigen' from dcoords (m, K) = F d), then the eigen rule's
  // solve at a re-orthonormalisation.
  void step(const Reframe<T>& reframe, int64_t n, const T* norms, const T* dproj,
            const T* dcoords, int64_t m, Frame<T>& fr, T* scale) {
    follow(reframe.change);
    whitening_scale(norms, K, eps, scale);
    if (m > 0) {
      if (h.eigen()) {
        if (fr.framed) {
          double w_old, w_new;
          amnesic_weights(double(*dcov_count + 1), moment_weights, &w_old, &w_new);
          accumulate_outer(dcov, K, dcoords, m, w_old, w_new);
          *dcov_count += 1;
        }
      } else {
        dz.resize(size_t(m * K));
        for (int64_t q = 0; q < m; ++q) {
          for (int64_t j = 0; j < K; ++j) dz[q * K + j] = scale[j] * dproj[q * K + j];
        }
        derivative_step(dz.data(), m, n);
        slowness_average(dz.data(), m);
      }
      nder += 1;
    }
    if (reframe.done) solve_at(n, fr, norms);
  }

  // The slow features y = W (scale * proj) of B samples whose projections on the
  // vectors are proj (B, K): the whitened coordinates without forming S; y's rows are
  // stride apart.
  void outputs(const T* scale, const T* proj, int64_t B, T* y, int64_t stride) const {
    for (int64_t b = 0; b < B; ++b) {
      T* yb = y + b * stride;
      for (int64_t i = 0; i < J; ++i) {
        T acc = T(0);
        for (int64_t j = 0; j < K; ++j) acc += W[i * K + j] * (scale[j] * proj[b * K + j]);
        yb[i] = acc;
      }
    }
  }

 private:
  // rule 'cimca' (IncSFA._cimca_step): the gamma estimator (the one-component CCIPCA of
  // the whitened derivatives), then past the warm-up the rate schedule, the rate cap and
  // one CIMCA step on the m derivatives dz (m, K).
  void derivative_step(const T* dz, int64_t m, int64_t n) {
    derivative_batch(dv, dcnt, K, dz, m, am, tol, coef);
    dnorm = std::sqrt(dot(dv, dv, K));  // gamma uses it: no closed-form drift here
    dn += 1;
    if (n <= h.mca_start) return;
    const CIMCAHyper& c = *h.cimca;
    const T gamma = c.gamma ? T(*c.gamma) : T(c.gamma_margin) * dnorm;
    // A step is stable only while lr (size + gamma) < 1 (IncSFA._cimca_step).
    const T cap = T(1) / (T(1) + derivative_size(dz, m, K, gwork) + gamma);
    for (int64_t i = 0; i < J; ++i) {
      T rate = lr0[i];
      if (c.lr_half_life) rate = rate / (T(1) + T(nder) / T(*c.lr_half_life));
      lr[i] = std::min(rate, cap);
    }
    cimca_batch(W, J, K, dz, m, lr.data(), gamma, work);
  }

  // rule 'cimca': each feature's running mean squared response to the derivatives.
  void slowness_average(const T* dz, int64_t m) {
    T w_old, w_new;
    amnesic_weights(T(nder + 1), am, &w_old, &w_new);
    for (int64_t i = 0; i < J; ++i) {
      T speed = T(0);
      for (int64_t q = 0; q < m; ++q) {
        const T response = dot(W + i * K, dz + q * K, K);
        speed += response * response;
      }
      slow[i] = slow[i] * w_old + w_new * (speed / T(m));
    }
  }

  // IncSFA._follow_frame: the derivative statistics into the moved frame.
  void follow(const T* change) {
    if (!h.eigen() || change == nullptr) return;
    mirror(dcov, K);
    carry_in_place(dcov, K, change);
  }

  // IncSFA._solve_at, at a re-orthonormalisation.
  void solve_at(int64_t n, Frame<T>& fr, const T* norms) {
    if (!h.eigen() || n <= h.mca_start) return;
    if (*fr.count < K || *dcov_count < K) return;
    fr.finish();
    mirror(dcov, K);
    // subspace.mean_square_norm: |m|^2 + tr C, the samples' rounding scale
    double square = 0.0;
    for (int64_t i = 0; i < I; ++i) square += double(mean[i]) * double(mean[i]);
    for (int64_t j = 0; j < K; ++j) square += fr.covariance[j * K + j];
    solve_slow(fr.covariance, dcov, K, J, double(eps), square, norms, W, slow);
  }
};

// ------------------------------------------------------------------------------------
// IncSFA layer: the loop of IncSFA._learn for one stream.
// ------------------------------------------------------------------------------------
template <typename T>
void incsfa_loop_impl(const at::Tensor& x, const at::Tensor& is_init, IncSFAState& s,
                      const at::Tensor& base_lr, const IncSFAHyper& h, at::Tensor& out) {
  const int64_t steps = x.size(0), I = x.size(1), K = s.whitening.vectors.size(0);
  const Amnesia<T> am = amnesia_of<T>(h.whitening);
  const T* xs = x.data_ptr<T>();
  // Rows may be apart by more than I (incsfa_fields_loop hands in views of (T, F, I)).
  const int64_t x_stride = x.stride(0);
  const bool* starts = is_init.defined() && is_init.numel() > 0 ? is_init.data_ptr<bool>()
                                                                 : nullptr;
  T* m = s.whitening.running_mean.data_ptr<T>();
  AlignedRows<T> rows(s.whitening.vectors.data_ptr<T>(), K, I, x.options());
  T* V = rows.data;
  const int64_t ld = rows.ld;
  int64_t* cnt = s.whitening.counts.data_ptr<int64_t>();
  T* prev = s.previous_input.data_ptr<T>();
  int64_t n = s.whitening.n_samples.item<int64_t>();
  bool has_previous = s.has_previous.item<bool>();
  const bool collect = out.defined() && out.numel() > 0;
  const int64_t out_stride = collect ? out.stride(0) : 0;
  Frame<T> fr(s.whitening, h.whitening);
  SlowFeatures<T> sf(s, h, am, base_lr);

  at::Tensor work = at::zeros({3, ld}, x.options());  // padding stays zero
  T* u = work.data_ptr<T>();
  T* r = u + ld;
  T* d = r + ld;
  std::vector<T> norms(K), proj(K), dproj(K), scale(K), coords(K), dcoords(K);
  row_norms(V, K, ld, norms.data(), ld);
  for (int64_t t = 0; t < steps; ++t) {
    const T* sample = xs + t * x_stride;
    n += 1;
    const bool learns = has_previous && !(starts != nullptr && starts[t]);
    T rr, a;
    prepare_sample(sample, m, h.whitening.center, n, am, I, V, prev, u, r,
                   learns ? d : nullptr, &rr, &a);
    // The whitened derivative feeds CIMCA only; the eigen rule learns from F d.
    PassOutputs<T> want;
    want.proj = collect ? proj.data() : nullptr;
    want.d = learns ? d : nullptr;
    want.dproj = learns && !h.eigen() ? dproj.data() : nullptr;
    const Reframe<T> reframe =
        whiten_sample(fr, V, ld, cnt, norms.data(), K, I, n, m, u, r, rr, a, am, want,
                      coords.data(), learns && h.eigen() ? dcoords.data() : nullptr);
    sf.step(reframe, n, norms.data(), dproj.data(), dcoords.data(), learns ? 1 : 0, fr,
            scale.data());
    std::copy(sample, sample + I, prev);
    has_previous = true;
    if (collect) sf.outputs(scale.data(), proj.data(), 1, out.data_ptr<T>() + t * out_stride, 0);
  }
  rows.store(s.whitening.vectors.data_ptr<T>(), K, I);
  s.whitening.n_samples.fill_(n);
  sf.store(s);
  fr.finish();
  s.has_previous.fill_(has_previous);
}

// x is (T, I), or (1, T, I) as the operator lays one stream out (viewed here as (T, I):
// each Python view is a tensor op of its own, and one-sample calls are the common case); out
// and is_init likewise.
void incsfa_loop(const at::Tensor& input, const at::Tensor& input_starts,
                 const std::vector<at::Tensor>& state, const at::Tensor& base_lr,
                 const IncSFAHyper& h, at::Tensor input_out) {
  const bool one_of_streams = input.dim() == 3;
  TORCH_CHECK(input.dim() == 2 || (one_of_streams && input.size(0) == 1),
              "torch_incsfa native: expected (T, I) or (1, T, I) input");
  const at::Tensor x = one_of_streams ? input.select(0, 0) : input;
  const bool has_starts = input_starts.defined() && input_starts.numel() > 0;
  const at::Tensor is_init =
      one_of_streams && has_starts ? input_starts.select(0, 0) : input_starts;
  const bool collect = input_out.defined() && input_out.numel() > 0;
  at::Tensor out = one_of_streams && collect ? input_out.select(0, 0) : input_out;
  check_cpu_contiguous(x, "x");
  IncSFAState s = incsfa_state(state, x.scalar_type());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "incsfa_loop", [&] {
    incsfa_loop_impl<scalar_t>(x, is_init, s, base_lr, h, out);
  });
}

// F independent IncSFA layers of one shape and hyperparameters (ReceptiveFields'
// fields): x (T, F, I) as gathered, layer f learning from x[:, f] with its own state,
// as F calls of incsfa_loop would (bit-identical), in one call from Python; out is
// (T, F, J) (or empty). The fields are split over torch's intra-op threads (each
// field's loop stays single-threaded).
void incsfa_fields_loop(const at::Tensor& x, const at::Tensor& is_init,
                        const std::vector<std::vector<at::Tensor>>& states,
                        const std::vector<at::Tensor>& base_lrs, const IncSFAHyper& h,
                        at::Tensor out) {
  check_cpu_contiguous(x, "x");
  TORCH_CHECK(x.dim() == 3, "torch_incsfa native: fields input must be (T, F, I)");
  const int64_t fields = x.size(1);
  TORCH_CHECK(int64_t(states.size()) == fields && int64_t(base_lrs.size()) == fields,
              "torch_incsfa native: one state and one rate vector per field");
  const bool collect = out.defined() && out.numel() > 0;
  if (collect) check_cpu_contiguous(out, "out");
  std::vector<IncSFAState> field_states;
  for (const auto& state : states) field_states.push_back(incsfa_state(state, x.scalar_type()));
  at::parallel_for(0, fields, 1, [&](int64_t begin, int64_t end) {
    for (int64_t f = begin; f < end; ++f) {
      IncSFAState& s = field_states[size_t(f)];
      at::Tensor field_out = collect ? out.select(1, f) : out;
      AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "incsfa_fields_loop", [&] {
        incsfa_loop_impl<scalar_t>(x.select(1, f), is_init, s, base_lrs[size_t(f)], h,
                                   field_out);
      });
    }
  });
}

}  // namespace
