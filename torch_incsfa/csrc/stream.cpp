// Native CPU inner loops of CCIPCA and IncSFA: the per-sample rules of ccipca.py,
// cimca.py and incsfa.py, run over a whole chunk of samples without returning to Python.
//
// Why C++: CCIPCA's deflation is sequential over the components and the samples are
// sequential over time, so a step is ~K small dependent vector operations. In PyTorch
// each costs a dispatch (~5 us); here a step is 2 fused passes over each component
// (O(I K) flops, the vectors stay in L1/L2), which is what makes 20k+ updates/s possible.
//
// Semantics are those of the Python reference path, equal up to float rounding (the
// tests compare both on random streams). Where the arithmetic is reordered it is said.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <pybind11/stl.h>
#include <torch/csrc/utils/pybind.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <vector>

// MKL's per-thread thread count, C interface (what mkl_service.h maps
// mkl_set_num_threads_local to; the lower-case symbol is the Fortran one, taking a
// pointer). Exported by the x86 builds of libtorch_cpu, absent elsewhere: then the weak
// symbol is null and BLAS keeps torch's setting.
extern "C" int MKL_Set_Num_Threads_Local(int) __attribute__((weak));
// The OpenMP runtime torch loads (libgomp in the x86 wheels): the number of threads of the
// calling thread's next parallel regions, an ICV of that thread only. Weak as above.
extern "C" void omp_set_num_threads(int) __attribute__((weak));
extern "C" int omp_get_max_threads(void) __attribute__((weak));

namespace {

// The GEMMs inside the loops are small (~10^6..10^7 multiply-adds, a few per time step),
// and so are the K x K LAPACK calls of the subspace statistics: forking threads for each
// costs more than it saves, and on a machine whose cores are shared with other jobs the
// threads waiting for a busy core slow a call down a hundredfold (measured under load,
// 2 torch threads: a 40 x 40 Cholesky + eigh took 7-17 ms, 0.1 ms on one thread). So
// BLAS/LAPACK runs single-threaded inside the loops unless one product is large. Both
// MKL's thread-local count and the calling thread's OpenMP count are needed: MKL's LAPACK
// still opens OpenMP regions with MKL's count at one.
constexpr double kThreadedGemm = 1 << 26;  // multiply-adds

class BlasThreads {
 public:
  explicit BlasThreads(double multiply_adds) {
    if (multiply_adds >= kThreadedGemm) return;
    if (MKL_Set_Num_Threads_Local != nullptr) {
      previous_mkl_ = MKL_Set_Num_Threads_Local(1);
      mkl_ = true;
    }
    if (omp_set_num_threads != nullptr && omp_get_max_threads != nullptr) {
      previous_omp_ = omp_get_max_threads();
      if (previous_omp_ != 1) {
        omp_set_num_threads(1);
        omp_ = true;
      }
    }
  }
  ~BlasThreads() {
    if (omp_) omp_set_num_threads(previous_omp_);
    if (mkl_) MKL_Set_Num_Threads_Local(previous_mkl_);
  }
  BlasThreads(const BlasThreads&) = delete;
  BlasThreads& operator=(const BlasThreads&) = delete;

 private:
  int previous_mkl_ = 0, previous_omp_ = 1;
  bool mkl_ = false, omp_ = false;
};

// Same floor as _TINY in ccipca.py / cimca.py (a norm clamp that keeps 0/0 out).
constexpr double kTiny = 1e-30;
constexpr double kUnrecordedRatio = 100.0;  // subspace.UNRECORDED_RATIO
// hyper.ROUNDING_ULPS: a part of a centred sample new against the frame starts a
// component only above this many eps of the running mean's norm.
constexpr double kRoundingUlps = 16;

template <typename T>
struct Amnesia {
  T n1, n2, c, r;
};

// amnesic.amnesic_weights for one count n (n >= 1), in the statistics dtype as there.
template <typename T>
inline void amnesic_weights(T n, const Amnesia<T>& a, T* w_old, T* w_new) {
  T ell;
  if (n < a.n1) {
    ell = T(0);
  } else if (n < a.n2) {
    ell = (a.n2 > a.n1) ? a.c * (n - a.n1) / (a.n2 - a.n1) : a.c;
  } else {
    ell = a.c + (n - a.n2) / a.r;
  }
  const T cap = std::max(n - T(1), T(0));
  ell = std::min(ell, cap);
  *w_old = (n - T(1) - ell) / n;
  *w_new = (T(1) + ell) / n;
}

// Partial sums per lane in the component pass and in sumsq: 64 bytes of each.
template <typename T>
constexpr int kPassLanes = 64 / int(sizeof(T));

// The lanes of a partial sum added pairwise (a fixed tree the compiler turns into a
// few vector shuffles), then the tail: a chain of L scalar additions per reduction
// would cost more than the vector loop itself at I ~ 1,000.
template <typename T, int L>
inline T lane_sum(T (&acc)[L], T tail) {
  for (int width = L / 2; width > 0; width /= 2) {
    for (int l = 0; l < width; ++l) acc[l] += acc[l + width];
  }
  return acc[0] + tail;
}

// a . b: one vector of partial sums (short vectors, K ~ 40, are the common case here).
template <typename T>
inline T dot(const T* __restrict a, const T* __restrict b, int64_t n) {
  constexpr int L = kPassLanes<T>;
  T acc[L] = {};
  int64_t i = 0;
  for (; i + L <= n; i += L) {
    for (int l = 0; l < L; ++l) acc[l] += a[i + l] * b[i + l];
  }
  T s = T(0);
  for (; i < n; ++i) s += a[i] * b[i];
  return lane_sum(acc, s);
}

// |v|^2 with exactly the arithmetic of the `nn` sum in component_pass (same lanes,
// same order): the norm a chunk starts from is bit-identical to the one a longer call
// would have carried over from its previous sample. (a and b of dot may alias: both
// are only read.)
template <typename T>
inline T sumsq(const T* v, int64_t n) {
  return dot(v, v, n);
}

// The one pass over component j of a CCIPCA step: v_j' = w_old v_j + coef r, then the
// deflation r -= beta v_j', accumulating what the next step needs: r . v_{j+1}, |r|^2,
// |v_j'|^2, and where asked v_j' . u (kProj: the output), v_j' . d (kDeriv: the
// whitened derivative) and f_j . u, f_j . d (kFrame 1 or 2: the sample's and the
// derivative's coordinates in the frame, row j of it being f). All coefficients are known
// before the pass (see ccipca_sample), so the vector is read and written once, and the
// frame's coordinates ride along instead of a second sweep over the sample.
//
// The instantiations differ only in sums that feed nothing else: v_j', r and the three
// common sums are the same expressions in all of them (tests check that update() leaves
// exactly the state forward() leaves), and f_j . u sums the products in the lanes and
// order of dot().
template <typename T, bool kProj, bool kDeriv, int kFrame>
inline void component_pass(T* __restrict v, T* __restrict r, const T* __restrict next,
                           const T* __restrict u, const T* __restrict d,
                           const T* __restrict f, int64_t I, T w_old, T coef, T beta,
                           T* __restrict sums) {
  constexpr int L = kPassLanes<T>;
  T a_[L] = {}, rr_[L] = {}, nn_[L] = {}, pu_[L] = {}, pd_[L] = {}, fu_[L] = {}, fd_[L] = {};
  int64_t i = 0;
  for (; i + L <= I; i += L) {
    for (int l = 0; l < L; ++l) {
      const T vi = w_old * v[i + l] + coef * r[i + l];
      v[i + l] = vi;
      const T ri = r[i + l] - beta * vi;
      r[i + l] = ri;
      a_[l] += ri * next[i + l];
      rr_[l] += ri * ri;
      nn_[l] += vi * vi;
      if constexpr (kProj) pu_[l] += vi * u[i + l];
      if constexpr (kDeriv) pd_[l] += vi * d[i + l];
      if constexpr (kFrame >= 1) fu_[l] += f[i + l] * u[i + l];
      if constexpr (kFrame >= 2) fd_[l] += f[i + l] * d[i + l];
    }
  }
  T a = T(0), rr = T(0), nn = T(0), pu = T(0), pd = T(0), fu = T(0), fd = T(0);
  for (; i < I; ++i) {
    const T vi = w_old * v[i] + coef * r[i];
    v[i] = vi;
    const T ri = r[i] - beta * vi;
    r[i] = ri;
    a += ri * next[i];
    rr += ri * ri;
    nn += vi * vi;
    if constexpr (kProj) pu += vi * u[i];
    if constexpr (kDeriv) pd += vi * d[i];
    if constexpr (kFrame >= 1) fu += f[i] * u[i];
    if constexpr (kFrame >= 2) fd += f[i] * d[i];
  }
  sums[0] = lane_sum(a_, a);
  sums[1] = lane_sum(rr_, rr);
  sums[2] = kProj ? lane_sum(pu_, pu) : T(0);
  sums[3] = kDeriv ? lane_sum(pd_, pd) : T(0);
  sums[4] = lane_sum(nn_, nn);
  sums[5] = kFrame >= 1 ? lane_sum(fu_, fu) : T(0);
  sums[6] = kFrame >= 2 ? lane_sum(fd_, fd) : T(0);
}

// component_pass with its sums chosen at run time (12 instantiations).
template <typename T, bool kProj, bool kDeriv>
inline void component_pass_framed(int frame, T* v, T* r, const T* next, const T* u,
                                  const T* d, const T* f, int64_t I, T w_old, T coef, T beta,
                                  T* sums) {
  if (frame == 2) {
    component_pass<T, kProj, kDeriv, 2>(v, r, next, u, d, f, I, w_old, coef, beta, sums);
  } else if (frame == 1) {
    component_pass<T, kProj, kDeriv, 1>(v, r, next, u, d, f, I, w_old, coef, beta, sums);
  } else {
    component_pass<T, kProj, kDeriv, 0>(v, r, next, u, d, f, I, w_old, coef, beta, sums);
  }
}

template <typename T>
inline void component_pass_any(bool proj, bool deriv, int frame, T* v, T* r, const T* next,
                               const T* u, const T* d, const T* f, int64_t I, T w_old, T coef,
                               T beta, T* sums) {
  if (proj && deriv) {
    component_pass_framed<T, true, true>(frame, v, r, next, u, d, f, I, w_old, coef, beta, sums);
  } else if (proj) {
    component_pass_framed<T, true, false>(frame, v, r, next, u, d, f, I, w_old, coef, beta,
                                          sums);
  } else if (deriv) {
    component_pass_framed<T, false, true>(frame, v, r, next, u, d, f, I, w_old, coef, beta,
                                          sums);
  } else {
    component_pass_framed<T, false, false>(frame, v, r, next, u, d, f, I, w_old, coef, beta,
                                           sums);
  }
}

// One CCIPCA step (ccipca.ccipca_update, both of its paths) on the centred sample u.
//
// V (K rows, ld apart) and counts (K) are updated in place; norms (K) holds |v_j| on entry and the
// new norms on exit (row_norms of the new V). r (I,) holds the residual: on entry the
// centred sample u itself, with rr = |u|^2 and a = u . v_0 (computed by the caller in
// its pass over the sample). What `out` asks for comes out of the same passes: the
// output, the derivative and the frame's coordinates need no pass of their own.
//
// Reordered arithmetic: |v_j'|^2 and r . v_j' are computed in closed form from
// a = r . v_j, |v_j| and |r|^2 (a sum of non-negative terms and a product: no
// cancellation), so that the deflation coefficient beta = (r . v_j') / |v_j'|^2 is
// known before the pass and update + deflation fuse into one sweep.
//
// What a CCIPCA step also reads out of its passes; each is null when not wanted.
template <typename T>
struct PassOutputs {
  T* proj = nullptr;         // (K) v_j' . u: the output
  const T* d = nullptr;      // (I) the derivative, for dproj and dcoords
  T* dproj = nullptr;        // (K) v_j' . d: the whitened derivative (rule 'cimca')
  const T* frame = nullptr;  // (K, ld) the frame's rows, padded like V
  T* coords = nullptr;       // (K) f_j . u
  T* dcoords = nullptr;      // (K) f_j . d (needs coords)
};

template <typename T>
void ccipca_sample(T* __restrict V, int64_t ld, int64_t* __restrict counts,
                   T* __restrict norms, int64_t K, int64_t I, const T* __restrict u,
                   T* __restrict r, T rr, T a,
                   const Amnesia<T>& am, T init_tolerance, const PassOutputs<T>& out,
                   bool defer_starts = false) {
  const int frame_sums = out.coords == nullptr ? 0 : (out.dcoords == nullptr ? 1 : 2);
  const T tiny = T(kTiny);
  // A component starts only on a residual carrying a new direction (ccipca_update);
  // with defer_starts not here at all: Frame::start begins it from what is new against
  // the frame.
  const T floor = defer_starts ? std::numeric_limits<T>::infinity()
                               : init_tolerance * init_tolerance * rr;
  // The components usually share one count: their amnesic weights are computed once.
  int64_t weights_of = -1;
  T cached_old = T(1), cached_new = T(0);
  for (int64_t j = 0; j < K; ++j) {
    T* __restrict v = V + j * ld;
    const T norm = norms[j];
    T w_old = T(1), coef = T(0), nn, rv;
    if (counts[j] > 0) {
      if (counts[j] + 1 != weights_of) {
        weights_of = counts[j] + 1;
        amnesic_weights(T(weights_of), am, &cached_old, &cached_new);
      }
      w_old = cached_old;
      const T w_new = cached_new;
      coef = w_new * (a / std::max(norm, tiny));
      nn = w_old * w_old * norm * norm + T(2) * w_old * coef * a + coef * coef * rr;
      rv = w_old * a + coef * rr;
      counts[j] += 1;
    } else if (rr > floor) {  // v_j' = r: starts with the residual itself
      w_old = T(0);
      coef = T(1);
      nn = rr;
      rv = rr;
      counts[j] += 1;
    } else {  // not started, stays as it is (zero)
      nn = norm * norm;
      rv = a;
    }
    const T clamped = std::max(std::sqrt(nn), tiny);
    const T beta = (rv / clamped) / clamped;
    // After the last component the residual is not needed: `next` may be anything.
    const T* next = (j + 1 < K) ? V + (j + 1) * ld : v;
    T sums[7];
    const T* f = frame_sums > 0 ? out.frame + j * ld : nullptr;
    component_pass_any(out.proj != nullptr, out.dproj != nullptr, frame_sums, v, r, next, u,
                       out.d, f, I, w_old, coef, beta, sums);
    a = sums[0];
    rr = sums[1];
    if (out.proj != nullptr) out.proj[j] = sums[2];
    if (out.dproj != nullptr) out.dproj[j] = sums[3];
    if (frame_sums > 0) out.coords[j] = sums[5];
    if (frame_sums > 1) out.dcoords[j] = sums[6];
    // The norm the next sample starts from: of the stored vector, summed like sumsq
    // (row_norms) does at the start of a call, so where a stream is cut into calls, or
    // restored from a checkpoint, cannot change a bit.
    norms[j] = std::sqrt(sums[4]);
  }
}

// A (rows, cols) view of raw memory whose rows are ld elements apart (no copy).
// Storage on 64-byte boundaries for the scratch matrices handed to the BLAS inside the
// loops: a BLAS may choose its kernel, and so its order of additions, by the operands'
// alignment, and a plain std::vector lands wherever the heap has room, so a stream cut
// into calls could round differently. (The large operands are torch allocations or the
// padded workspaces, 64-byte aligned already.)
template <typename T>
struct Aligned64 {
  using value_type = T;
  Aligned64() = default;
  template <typename U>
  Aligned64(const Aligned64<U>&) {}
  T* allocate(std::size_t n) {
    return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64)));
  }
  void deallocate(T* p, std::size_t) { ::operator delete(p, std::align_val_t(64)); }
  template <typename U>
  bool operator==(const Aligned64<U>&) const { return true; }
  template <typename U>
  bool operator!=(const Aligned64<U>&) const { return false; }
};
template <typename T>
using AlignedVector = std::vector<T, Aligned64<T>>;

template <typename T>
at::Tensor wrap(T* data, int64_t rows, int64_t cols, int64_t ld = -1) {
  return at::from_blob(data, {rows, cols}, {ld < 0 ? cols : ld, 1},
                       at::TensorOptions().dtype(c10::CppTypeToScalarType<T>::value));
}

// One pass of classical Gram-Schmidt: q (n) minus its projections on the `rows`
// orthonormal vectors of basis (stride apart); coef (rows) is scratch.
template <typename T>
void project_out(T* __restrict q, const T* basis, int64_t rows, int64_t stride, int64_t n,
                 T* coef) {
  for (int64_t i = 0; i < rows; ++i) coef[i] = dot(basis + i * stride, q, n);
  for (int64_t i = 0; i < rows; ++i) {
    const T* __restrict b = basis + i * stride;
    const T c = coef[i];
#pragma omp simd
    for (int64_t k = 0; k < n; ++k) q[k] -= c * b[k];
  }
}

// Classical Gram-Schmidt of the rows, reorthogonalised when a row lost much of its
// length (Daniel et al. 1976). K passes over V: only the fallback of the one below.
template <typename T>
void gram_schmidt_rows(T* __restrict V, int64_t K, int64_t I, int64_t ld, T* __restrict units,
                       T* __restrict coef) {
  const T tiny = T(kTiny);
  for (int64_t j = 0; j < K; ++j) {
    T* __restrict v = V + j * ld;
    T* __restrict q = units + j * I;
    const T length = std::sqrt(dot(v, v, I));
    std::copy(v, v + I, q);
    T left = length;
    bool converged = j == 0;
    for (int pass = 0; pass < 2 && j > 0; ++pass) {
      project_out(q, units, j, I, I, coef);
      const T before = left;
      left = std::sqrt(dot(q, q, I));
      if (left > T(0.7071) * before) {
        converged = true;
        break;
      }
    }
    if (!converged) {
      // Row j lies (numerically) in the span of rows < j: what is left is rounding
      // noise, confined to the same coordinates, and no longer orthogonal once
      // normalised. Complete the basis as Householder QR does: with the coordinate
      // axis least covered by the rows so far, orthogonalised twice.
      int64_t axis = 0;
      T best = T(2);
      for (int64_t k = 0; k < I; ++k) {
        T covered = 0;
        for (int64_t i = 0; i < j; ++i) covered += units[i * I + k] * units[i * I + k];
        if (covered < best) best = covered, axis = k;
      }
      std::fill(q, q + I, T(0));
      q[axis] = T(1);
      for (int pass = 0; pass < 2; ++pass) {
        for (int64_t i = 0; i < j; ++i) coef[i] = dot(units + i * I, q, I);
        for (int64_t i = 0; i < j; ++i) {
          const T* __restrict qi = units + i * I;
          const T c = coef[i];
          for (int64_t k = 0; k < I; ++k) q[k] -= c * qi[k];
        }
      }
      left = std::sqrt(dot(q, q, I));
    }
    const T inv = T(1) / std::max(left, tiny);
#pragma omp simd
    for (int64_t k = 0; k < I; ++k) {
      q[k] *= inv;
      v[k] = q[k] * length;
    }
  }
}

// ccipca.orthonormalize: Gram-Schmidt of the rows in order, each keeping its norm and
// its sign. Done as Cholesky QR: with the correlation matrix of the rows
// D^-1 V V^T D^-1 = L L^T (D = row norms), Q = L^-1 D^-1 V has orthonormal rows and
// row j of Q combines rows <= j with a positive weight on row j, which is exactly the
// Gram-Schmidt (= sign-fixed QR) result. One GEMM and one blocked triangular sweep
// read V twice instead of K times. CCIPCA's rows are nearly orthogonal (they are
// re-orthonormalised regularly), so the correlation matrix is well conditioned and
// Cholesky QR is as accurate as Householder here; if it is not positive definite
// (degenerate rows), Gram-Schmidt takes over. units is a (K, I) scratch.
//
// Cholesky QR's rounding error grows like eps / L_jj^2, so it only runs while every
// row keeps at least sqrt(kCholeskyFloor) = 30% of its length away from the rows before
// it (the steady state, where L_jj ~ 1); nearly dependent rows take the Gram-Schmidt
// path, whose error grows like eps / L_jj only.
constexpr double kCholeskyFloor = 0.09;
template <typename T>
void orthonormalize_rows(T* __restrict V, int64_t K, int64_t I, int64_t ld,
                         T* __restrict units, T* __restrict coef) {
  at::Tensor gram;
  {
    BlasThreads threads(double(K) * K * I);
    gram = at::mm(wrap(V, K, I, ld), wrap(V, K, I, ld).t()).to(at::kDouble).contiguous();
  }
  const double* g = gram.data_ptr<double>();
  std::vector<double> length(K), L(size_t(K * K), 0.0);
  for (int64_t j = 0; j < K; ++j) length[j] = std::sqrt(std::max(g[j * K + j], 0.0));
  bool ok = true;
  for (int64_t j = 0; j < K && ok; ++j) {
    for (int64_t i = 0; i <= j; ++i) {
      double acc = g[j * K + i] / (std::max(length[j], kTiny) * std::max(length[i], kTiny));
      for (int64_t k = 0; k < i; ++k) acc -= L[j * K + k] * L[i * K + k];
      if (i < j) {
        L[j * K + i] = acc / L[i * K + i];
      } else if (acc > kCholeskyFloor) {
        L[j * K + j] = std::sqrt(acc);
      } else {
        ok = false;
      }
    }
  }
  if (!ok) {
    gram_schmidt_rows(V, K, I, ld, units, coef);
    return;
  }
  // Row j of Q = (v_j / |v_j| - sum_{i<j} L_ji q_i) / L_jj, then every row gets its
  // length back. Column blocks of one vector width: the block's unit rows stay in a
  // (K, kLanes) tile in L1, so V is read and written once and the K^2/2 multiply-adds
  // of the block never touch memory beyond the tile.
  constexpr int kLanes = kPassLanes<T>;
  std::vector<T> scale_in(K), lij(size_t(K * K)), inv_diag(K), len(K);
  for (int64_t j = 0; j < K; ++j) {
    scale_in[j] = T(1.0 / std::max(length[j], kTiny));
    inv_diag[j] = T(1.0 / L[j * K + j]);
    len[j] = T(length[j]);
    for (int64_t i = 0; i < j; ++i) lij[j * K + i] = T(L[j * K + i]);
  }
  // One 64-byte vector of T (GCC vector extension; unaligned loads and stores). Four
  // column blocks at a time: their chains of K^2/2 dependent multiply-adds interleave
  // (one chain alone would wait on the FMA latency at every step).
  typedef T Vec __attribute__((vector_size(64), aligned(sizeof(T))));
  static_assert(sizeof(Vec) == kLanes * sizeof(T));
  constexpr int64_t kBlocks = 4;
  std::vector<T> tile_storage(size_t(K * kBlocks * kLanes));
  Vec* __restrict tile = reinterpret_cast<Vec*>(tile_storage.data());  // the unit rows
  for (int64_t start = 0; start < I; start += kBlocks * kLanes) {
    int64_t width[kBlocks];
    for (int64_t b = 0; b < kBlocks; ++b) {
      width[b] = std::clamp<int64_t>(I - start - b * kLanes, 0, kLanes);
    }
    for (int64_t j = 0; j < K; ++j) {
      T* __restrict row = V + j * ld + start;
      Vec acc[kBlocks];
      for (int64_t b = 0; b < kBlocks; ++b) {
        if (width[b] == kLanes) {
          acc[b] = *reinterpret_cast<const Vec*>(row + b * kLanes);
        } else {
          acc[b] = Vec{};
          for (int64_t l = 0; l < width[b]; ++l) acc[b][l] = row[b * kLanes + l];
        }
        acc[b] *= scale_in[j];
      }
      const T* __restrict c = lij.data() + j * K;
      for (int64_t i = 0; i < j; ++i) {
        const Vec* __restrict t = tile + i * kBlocks;
        for (int64_t b = 0; b < kBlocks; ++b) acc[b] -= c[i] * t[b];
      }
      for (int64_t b = 0; b < kBlocks; ++b) {
        acc[b] *= inv_diag[j];
        tile[j * kBlocks + b] = acc[b];
        const Vec out = acc[b] * len[j];
        if (width[b] == kLanes) {
          *reinterpret_cast<Vec*>(row + b * kLanes) = out;
        } else {
          for (int64_t l = 0; l < width[b]; ++l) row[b * kLanes + l] = out[l];
        }
      }
    }
  }
}

template <typename T>
void row_norms(const T* V, int64_t K, int64_t I, T* norms, int64_t ld = -1) {
  if (ld < 0) ld = I;
  for (int64_t j = 0; j < K; ++j) norms[j] = std::sqrt(sumsq(V + j * ld, I));
}

template <typename T>
void projections(const T* V, int64_t ld, int64_t K, int64_t I, const T* u, const T* d, T* proj,
                 T* dproj) {
  for (int64_t j = 0; j < K; ++j) {
    if (proj != nullptr) proj[j] = dot(V + j * ld, u, I);
    if (d != nullptr) dproj[j] = dot(V + j * ld, d, I);
  }
}

// ------------------------------------------------------------------------------------
// Hyperparameters, read by name from the tables of hyper.py (CCIPCAHyper.native(),
// IncSFAHyper.native()): {name: number}, an entry that is off (None there) left out,
// std::optional here. A missing required entry, an entry this file does not read and a
// value outside its domain are errors that name the entry, so the two sides cannot
// drift apart silently (as the slots of a positional list could).
// ------------------------------------------------------------------------------------
using HyperTable = std::map<std::string, double>;

class HyperReader {
 public:
  HyperReader(const HyperTable& table, const char* layer) : table_(table), layer_(layer) {}

  std::optional<double> optional(const char* key) {
    read_.insert(key);
    const auto it = table_.find(key);
    if (it == table_.end()) return std::nullopt;
    return it->second;
  }
  double number(const char* key) {
    const std::optional<double> value = optional(key);
    TORCH_CHECK(value.has_value(), "torch_incsfa native: ", layer_, " hyperparameter '", key,
                "' is missing");
    return *value;
  }
  bool flag(const char* key) {
    const double value = number(key);
    TORCH_CHECK(value == 0.0 || value == 1.0, "torch_incsfa native: ", layer_,
                " hyperparameter '", key, "' must be 0 or 1, got ", value);
    return value != 0.0;
  }
  // A whole number >= least, of an entry that was there.
  int64_t whole(const char* key, double value, int64_t least) const {
    TORCH_CHECK(value == std::floor(value) && value >= double(least), "torch_incsfa native: ",
                layer_, " hyperparameter '", key, "' must be a whole number >= ", least,
                ", got ", value);
    return static_cast<int64_t>(value);
  }
  // After the last read: an entry nobody read is one this file does not know.
  void finish() const {
    for (const auto& entry : table_) {
      TORCH_CHECK(read_.count(entry.first) > 0, "torch_incsfa native: unknown ", layer_,
                  " hyperparameter '", entry.first, "'");
    }
  }

 private:
  const HyperTable& table_;
  const char* layer_;
  std::set<std::string> read_;
};

// hyper.CCIPCAHyper.
struct CCIPCAHyper {
  Amnesia<double> amnesia;
  bool center;
  std::optional<int64_t> orthonormalize_every;  // absent: never
  bool rayleigh_ritz;
  bool track_subspace;
  double eps;
  double init_tolerance;
};

// hyper.CIMCA: what the loops read of it (the rates come as a tensor, schedule applied
// here).
struct CIMCAHyper {
  double gamma_margin;
  std::optional<double> gamma;         // absent: gamma_margin * |derivative eigenvector|
  std::optional<double> lr_half_life;  // absent: constant rates
};

// hyper.IncSFAHyper.
struct IncSFAHyper {
  CCIPCAHyper whitening;
  std::optional<CIMCAHyper> cimca;  // absent: rule 'eigen'
  int64_t mca_start;
  bool eigen() const { return !cimca.has_value(); }
};

CCIPCAHyper read_ccipca_hyper(HyperReader& in) {
  CCIPCAHyper h;
  h.amnesia = Amnesia<double>{in.number("amnesia_n1"), in.number("amnesia_n2"),
                              in.number("amnesia_c"), in.number("amnesia_r")};
  h.center = in.flag("center");
  if (const auto every = in.optional("orthonormalize_every")) {
    h.orthonormalize_every = in.whole("orthonormalize_every", *every, 1);
  }
  h.rayleigh_ritz = in.flag("rayleigh_ritz");
  h.track_subspace = in.flag("track_subspace");
  h.eps = in.number("eps");
  h.init_tolerance = in.number("init_tolerance");
  return h;
}

CCIPCAHyper ccipca_hyper(const HyperTable& table) {
  HyperReader in(table, "CCIPCA");
  const CCIPCAHyper h = read_ccipca_hyper(in);
  in.finish();
  return h;
}

IncSFAHyper incsfa_hyper(const HyperTable& table) {
  HyperReader in(table, "IncSFA");
  IncSFAHyper h{read_ccipca_hyper(in), std::nullopt, 0};
  const bool eigen = in.flag("eigen");
  h.mca_start = in.whole("mca_start", in.number("mca_start"), 0);
  const std::optional<double> margin = in.optional("gamma_margin"),
                              gamma = in.optional("gamma"),
                              half_life = in.optional("lr_half_life");
  if (eigen) {
    TORCH_CHECK(!margin && !gamma && !half_life, "torch_incsfa native: rule 'eigen' takes no "
                "CIMCA hyperparameter (gamma_margin, gamma, lr_half_life)");
  } else {
    TORCH_CHECK(margin.has_value(), "torch_incsfa native: IncSFA hyperparameter "
                "'gamma_margin' is missing (rule 'cimca')");
    h.cimca = CIMCAHyper{*margin, gamma, half_life};
  }
  in.finish();
  return h;
}

template <typename T>
Amnesia<T> amnesia_of(const CCIPCAHyper& h) {
  return Amnesia<T>{T(h.amnesia.n1), T(h.amnesia.n2), T(h.amnesia.c), T(h.amnesia.r)};
}

// ------------------------------------------------------------------------------------
// The layers' state: the tensors of state.py's records, named as there (the state_dict
// keys, IncSFAState.named()). The loops take them as a list in the order of a names
// table this extension exports (CCIPCA_STATE, INCSFA_STATE: the names they read), from
// which _native.py works out once which of a record's tensors go where, by name (and
// fails on a name the records do not have). Not a {name: tensor} dict:
// building and converting one costs ~7 us more per layer than the list (measured: 11 vs
// 4 us for 21 tensors), which ReceptiveFields pays per field and call, ~15% of a
// one-image call of 25 fields. Every tensor is read at the position of its name in the
// table (looked up once per process) and checked (CPU, contiguous, dtype).
// ------------------------------------------------------------------------------------
const std::vector<std::string> kCCIPCAFields = {
    "running_mean", "vectors", "counts", "n_samples", "frame", "frame_covariance",
    "frame_count"};

std::vector<std::string> ccipca_state_names(const std::string& prefix = "") {
  std::vector<std::string> names;
  for (const auto& field : kCCIPCAFields) names.push_back(prefix + field);
  return names;
}

// IncSFA's: all of the whitening's, the three the loops read of derivative_pca (it is
// uncentred and keeps no frame; its other four would be 4 more tensors to convert in
// every call, ReceptiveFields once per field), and the layer's own.
std::vector<std::string> incsfa_state_names() {
  std::vector<std::string> names = ccipca_state_names("whitening.");
  for (const char* name :
       {"derivative_pca.vectors", "derivative_pca.counts", "derivative_pca.n_samples",
        "mca_weights", "previous_input", "has_previous", "running_slowness", "n_derivatives",
        "derivative_covariance", "derivative_count"}) {
    names.push_back(name);
  }
  return names;
}

// The position of a name in a names table. Looked up once per process (the *_slots
// below are static): a call reads its tensors at the positions of their names, with no
// string work per call and layer.
size_t slot_of(const std::vector<std::string>& names, const std::string& name) {
  const auto it = std::find(names.begin(), names.end(), name);
  TORCH_CHECK(it != names.end(), "torch_incsfa native: no state '", name, "' in the table");
  return size_t(it - names.begin());
}

// The tensors of one state list, checked as they are read.
class StateReader {
 public:
  StateReader(const std::vector<at::Tensor>& tensors, const std::vector<std::string>& names,
              at::ScalarType stats, const char* layer)
      : tensors_(tensors), names_(names), stats_(stats), layer_(layer) {
    if (tensors.size() != names.size()) {
      std::string expected;
      for (const auto& name : names) expected += (expected.empty() ? "" : ", ") + name;
      TORCH_CHECK(false, "torch_incsfa native: ", layer, " state: expected ", names.size(),
                  " tensors (", expected, "), got ", tensors.size());
    }
  }
  at::Tensor stats(size_t slot) const { return take(slot, stats_); }
  // The K x K subspace moments: float64 whatever the statistics dtype (subspace.py).
  at::Tensor moments(size_t slot) const { return take(slot, at::kDouble); }
  at::Tensor count(size_t slot) const { return take(slot, at::kLong); }
  at::Tensor flag(size_t slot) const { return take(slot, at::kBool); }

 private:
  at::Tensor take(size_t slot, at::ScalarType dtype) const {
    const at::Tensor& t = tensors_[slot];
    TORCH_CHECK(t.device().is_cpu() && t.is_contiguous(), "torch_incsfa native: ", layer_,
                " state '", names_[slot], "' must be a contiguous CPU tensor");
    TORCH_CHECK(t.scalar_type() == dtype, "torch_incsfa native: ", layer_, " state '",
                names_[slot], "' must be ", dtype, ", got ", t.scalar_type());
    return t;
  }
  const std::vector<at::Tensor>& tensors_;
  const std::vector<std::string>& names_;
  at::ScalarType stats_;
  const char* layer_;
};

// state.CCIPCAState.
struct CCIPCAState {
  at::Tensor running_mean, vectors, counts, n_samples, frame, frame_covariance, frame_count;
};

// Where each tensor of a CCIPCAState is in a list (its names under prefix).
struct CCIPCASlots {
  size_t running_mean, vectors, counts, n_samples, frame, frame_covariance, frame_count;
};

CCIPCASlots ccipca_slots(const std::vector<std::string>& names, const std::string& prefix) {
  CCIPCASlots at;
  at.running_mean = slot_of(names, prefix + "running_mean");
  at.vectors = slot_of(names, prefix + "vectors");
  at.counts = slot_of(names, prefix + "counts");
  at.n_samples = slot_of(names, prefix + "n_samples");
  at.frame = slot_of(names, prefix + "frame");
  at.frame_covariance = slot_of(names, prefix + "frame_covariance");
  at.frame_count = slot_of(names, prefix + "frame_count");
  return at;
}

CCIPCAState read_ccipca_state(const StateReader& in, const CCIPCASlots& at) {
  CCIPCAState s;
  s.running_mean = in.stats(at.running_mean);
  s.vectors = in.stats(at.vectors);
  s.counts = in.count(at.counts);
  s.n_samples = in.count(at.n_samples);
  s.frame = in.stats(at.frame);
  s.frame_covariance = in.moments(at.frame_covariance);
  s.frame_count = in.count(at.frame_count);
  return s;
}

CCIPCAState ccipca_state(const std::vector<at::Tensor>& tensors, at::ScalarType stats) {
  static const std::vector<std::string> names = ccipca_state_names();
  static const CCIPCASlots at = ccipca_slots(names, "");
  return read_ccipca_state(StateReader(tensors, names, stats, "CCIPCA"), at);
}

// The part of state.CCIPCAState the loops use of IncSFA's derivative_pca.
struct DerivativeState {
  at::Tensor vectors, counts, n_samples;
};

// state.IncSFAState.
struct IncSFAState {
  CCIPCAState whitening;
  DerivativeState derivative_pca;
  at::Tensor mca_weights, previous_input, has_previous, running_slowness, n_derivatives;
  at::Tensor derivative_covariance, derivative_count;  // rule 'eigen'
};

struct IncSFASlots {
  CCIPCASlots whitening;
  struct {
    size_t vectors, counts, n_samples;
  } derivative_pca;
  size_t mca_weights, previous_input, has_previous, running_slowness, n_derivatives;
  size_t derivative_covariance, derivative_count;
};

IncSFASlots incsfa_slots(const std::vector<std::string>& names) {
  IncSFASlots at;
  at.whitening = ccipca_slots(names, "whitening.");
  at.derivative_pca.vectors = slot_of(names, "derivative_pca.vectors");
  at.derivative_pca.counts = slot_of(names, "derivative_pca.counts");
  at.derivative_pca.n_samples = slot_of(names, "derivative_pca.n_samples");
  at.mca_weights = slot_of(names, "mca_weights");
  at.previous_input = slot_of(names, "previous_input");
  at.has_previous = slot_of(names, "has_previous");
  at.running_slowness = slot_of(names, "running_slowness");
  at.n_derivatives = slot_of(names, "n_derivatives");
  at.derivative_covariance = slot_of(names, "derivative_covariance");
  at.derivative_count = slot_of(names, "derivative_count");
  return at;
}

IncSFAState incsfa_state(const std::vector<at::Tensor>& tensors, at::ScalarType stats) {
  static const std::vector<std::string> names = incsfa_state_names();
  static const IncSFASlots at = incsfa_slots(names);
  const StateReader in(tensors, names, stats, "IncSFA");
  IncSFAState s;
  s.whitening = read_ccipca_state(in, at.whitening);
  s.derivative_pca.vectors = in.stats(at.derivative_pca.vectors);
  s.derivative_pca.counts = in.count(at.derivative_pca.counts);
  s.derivative_pca.n_samples = in.count(at.derivative_pca.n_samples);
  s.mca_weights = in.stats(at.mca_weights);
  s.previous_input = in.stats(at.previous_input);
  s.has_previous = in.flag(at.has_previous);
  s.running_slowness = in.stats(at.running_slowness);
  s.n_derivatives = in.count(at.n_derivatives);
  s.derivative_covariance = in.moments(at.derivative_covariance);
  s.derivative_count = in.count(at.derivative_count);
  return s;
}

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
    orthonormalize_rows(V, track ? started : K, I, ld, units_.data(), coef_.data());
    if (!track) {
      row_norms(V, K, ld, norms, ld);
      return false;
    }
    return reframe(V, ld, norms, change_.data(), started);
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
// at most linalg.rank_tolerance of T), only its span is whitened and the directions
// beyond it are zero, slowness zero (see slow_directions).
template <typename T>
bool solve_slow(const double* C, const double* dC, int64_t K, int64_t J, double eps,
                const T* norms, T* W, T* slowness) {
  BlasThreads threads(double(K) * K * K);  // K x K LAPACK: one thread (see BlasThreads)
  at::Tensor c = double_copy(C, K, K);
  c = (c + c.t()) / 2;
  at::Tensor d = double_copy(dC, K, K);
  d = (d + d.t()) / 2;
  auto spectrum = at::linalg_eigh(c);  // ascending
  const at::Tensor& values = std::get<0>(spectrum);
  const double largest = values.abs().max().item<double>();
  const double tolerance = largest * double(K) * double(std::numeric_limits<T>::epsilon());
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


void check_cpu_contiguous(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), "torch_incsfa native: ", name, " must be on the CPU");
  TORCH_CHECK(t.is_contiguous(), "torch_incsfa native: ", name, " must be contiguous");
}

// The pass over one sample before the CCIPCA step: running mean (amnesic weights of
// the sample count n), centred sample u and residual r = u, |u|^2 and u . v_0, and
// (if d) the raw temporal difference d = sample - previous.
template <typename T>
void prepare_sample(const T* __restrict sample, T* __restrict mean, bool center, int64_t n,
                    const Amnesia<T>& am, int64_t I, const T* __restrict v0,
                    const T* __restrict previous, T* __restrict u, T* __restrict r,
                    T* __restrict d, T* rr_out, T* a_out) {
  T w_old = T(1), w_new = T(0);
  if (center) amnesic_weights(T(n), am, &w_old, &w_new);
  // The sums in fixed lanes (as dot), not `omp simd reduction`: that lets the compiler
  // pick the order, and it peels iterations to align `sample`, which sits at another
  // offset in every row of a chunk: one call and sample-by-sample calls would round
  // differently (seen on AVX2, 1e-15 after 63 steps).
  constexpr int L = kPassLanes<T>;
  T rr_[L] = {}, a_[L] = {};
  const auto one = [&](int64_t i) {
    const T m = center ? mean[i] * w_old + w_new * sample[i] : mean[i];
    mean[i] = m;
    const T ui = sample[i] - m;
    u[i] = ui;
    r[i] = ui;
    return ui;
  };
  int64_t i = 0;
  for (; i + L <= I; i += L) {
    for (int l = 0; l < L; ++l) {
      const T ui = one(i + l);
      rr_[l] += ui * ui;
      a_[l] += ui * v0[i + l];
    }
  }
  T rr = T(0), a = T(0);
  for (; i < I; ++i) {
    const T ui = one(i);
    rr += ui * ui;
    a += ui * v0[i];
  }
  rr = lane_sum(rr_, rr);
  a = lane_sum(a_, a);
  if (d != nullptr) {
#pragma omp simd
    for (int64_t i = 0; i < I; ++i) d[i] = sample[i] - previous[i];
  }
  *rr_out = rr;
  *a_out = a;
}

// The single-stream loops work on a copy of the (K, I) vectors whose rows are padded to
// whole 64-byte lines, on torch's 64-byte-aligned allocation, and on aligned (I,)
// vectors: with I = 900 floats a row is 3,600 bytes, so in the buffer itself most vector
// loads and stores of every row after the first would split two cache lines. The copy
// is O(K I) once per call. The padding is zero in every vector the passes touch (and
// stays zero: v' = w v + c r and r -= beta v' map zeros to zeros), so the passes run
// over whole vectors, without a scalar tail, and sum the same values.
template <typename T>
struct AlignedRows {
  at::Tensor storage;
  T* data;
  int64_t ld;
  AlignedRows(const T* src, int64_t rows, int64_t cols, const at::TensorOptions& options)
      : ld((cols + 15) / 16 * 16) {
    storage = at::zeros({std::max<int64_t>(rows, 1), ld}, options);
    data = storage.data_ptr<T>();
    for (int64_t j = 0; j < rows; ++j) {
      std::copy(src + j * cols, src + (j + 1) * cols, data + j * ld);
    }
  }
  void store(T* dst, int64_t rows, int64_t cols) const {
    for (int64_t j = 0; j < rows; ++j) {
      std::copy(data + j * ld, data + j * ld + cols, dst + j * cols);
    }
  }
};

// ------------------------------------------------------------------------------------
// The whitening stage, one sample at a time: CCIPCA._step and _finish_step, shared by the
// CCIPCA loop and the single-stream IncSFA loop.
// ------------------------------------------------------------------------------------

// One CCIPCA step on a sample prepared by prepare_sample (u, r = u, rr = |u|^2,
// a = u . v_0) for the vectors V (K rows ld apart, padded: see AlignedRows), then the
// re-orthonormalisation if due and the frame statistics. want.proj / want.d / want.dproj
// say which projections to return (PassOutputs); coords (K) gets F u and dcoords (K, or
// null) F d, the eigen rule's derivative. The coordinates ride along in the CCIPCA passes
// while the frame stays; after a re-orthonormalisation the projections are taken again,
// on the new vectors.
template <typename T>
Reframe<T> whiten_sample(Frame<T>& fr, T* V, int64_t ld, int64_t* cnt, T* norms, int64_t K,
                         int64_t I, int64_t n, const T* mean, const T* u, T* r, T rr, T a,
                         const Amnesia<T>& am, PassOutputs<T> want, T* coords, T* dcoords) {
  const bool fused = fr.stays(n);
  if (fused) {
    want.frame = fr.padded;
    want.coords = coords;
    want.dcoords = dcoords;
  }
  const T tol = T(fr.h.init_tolerance);
  // With subspace statistics a component starts from what is new against the frame.
  const bool defer = fr.track && cnt[K - 1] == 0;
  ccipca_sample(V, ld, cnt, norms, K, ld, u, r, rr, a, am, tol, want, defer);
  if (defer) {
    const int64_t j = fr.start(V, ld, cnt, norms, u, rr, tol, sumsq(mean, I), n);
    if (j >= 0) {  // its outputs, which the pass took with the zero row
      const T* v = V + j * ld;
      if (want.proj != nullptr) want.proj[j] = dot(v, u, ld);
      if (want.dproj != nullptr) want.dproj[j] = dot(v, want.d, ld);
      if (fused) {
        coords[j] = dot(fr.padded + j * fr.pld, u, fr.pld);
        if (dcoords != nullptr) dcoords[j] = dot(fr.padded + j * fr.pld, want.d, fr.pld);
      }
    }
  }
  const Reframe<T> reframe = fr.step(n, V, ld, cnt, norms);
  if (reframe.done) {
    projections(V, ld, K, I, u, want.dproj != nullptr ? want.d : nullptr, want.proj,
                want.dproj);
  }
  if (fr.framed) {
    if (!fused) fr.coordinates(u, dcoords != nullptr ? want.d : nullptr, coords, dcoords);
    fr.add(coords, 1, am, n);
  }
  return reframe;
}

// ------------------------------------------------------------------------------------
// CCIPCA layer: the loop of CCIPCA._learn. Writes, for every sample, the projections of
// the centred sample on the unnormalised vectors and their norms (the Python side sorts
// and scales them into the layer output).
// ------------------------------------------------------------------------------------
template <typename T>
void ccipca_loop_impl(const at::Tensor& x, CCIPCAState& s, const CCIPCAHyper& h,
                      at::Tensor& out_proj, at::Tensor& out_norms) {
  const int64_t steps = x.size(0), I = x.size(1), K = s.vectors.size(0);
  const Amnesia<T> am = amnesia_of<T>(h);
  const T* xs = x.data_ptr<T>();
  T* m = s.running_mean.data_ptr<T>();
  AlignedRows<T> rows(s.vectors.data_ptr<T>(), K, I, x.options());
  T* V = rows.data;
  const int64_t ld = rows.ld;
  int64_t* cnt = s.counts.data_ptr<int64_t>();
  int64_t n = s.n_samples.item<int64_t>();
  const bool collect = out_proj.defined() && out_proj.numel() > 0;
  Frame<T> fr(s, h);
  at::Tensor work = at::zeros({2, ld}, x.options());  // padding stays zero
  T* u = work.data_ptr<T>();
  T* r = u + ld;
  std::vector<T> norms(K), proj(K), coords(K);
  row_norms(V, K, ld, norms.data(), ld);
  for (int64_t t = 0; t < steps; ++t) {
    const T* sample = xs + t * I;
    n += 1;
    T rr, a;
    prepare_sample(sample, m, h.center, n, am, I, V, static_cast<const T*>(nullptr), u, r,
                   static_cast<T*>(nullptr), &rr, &a);
    PassOutputs<T> want;
    want.proj = collect ? proj.data() : nullptr;
    whiten_sample(fr, V, ld, cnt, norms.data(), K, I, n, m, u, r, rr, a, am, want, coords.data(),
                  static_cast<T*>(nullptr));
    if (collect) {
      T* op = out_proj.data_ptr<T>() + t * K;
      T* on = out_norms.data_ptr<T>() + t * K;
      std::copy(proj.begin(), proj.end(), op);
      std::copy(norms.begin(), norms.end(), on);
    }
  }
  rows.store(s.vectors.data_ptr<T>(), K, I);
  s.n_samples.fill_(n);
  fr.finish();
}

void ccipca_loop(const at::Tensor& x, const std::vector<at::Tensor>& state,
                 const CCIPCAHyper& h, at::Tensor out_proj, at::Tensor out_norms) {
  check_cpu_contiguous(x, "x");
  CCIPCAState s = ccipca_state(state, x.scalar_type());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ccipca_loop", [&] {
    ccipca_loop_impl<scalar_t>(x, s, h, out_proj, out_norms);
  });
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
        dcov_count(s.derivative_count.data_ptr<int64_t>()), lr0(base_lr.data_ptr<T>()),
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
    solve_slow(fr.covariance, dcov, K, J, double(eps), norms, W, slow);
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

// ------------------------------------------------------------------------------------
// IncSFA layer, B parallel streams: the loop of IncSFA._learn_streams.
//
// Once every component has started, a CCIPCA step on B samples is done in the span of
// the old vectors V and the centred samples U (Gram formulation): every vector and
// residual of the sequential deflation is a combination of the rows of Z = [V; U], so
// the recursion over the components runs on the small inner-product matrices
// G = V V^T, P = U V^T and Q = U U^T (O(K B (K + B)) flops), and the new vectors are
// one product V' = M Z. That turns ~4 K passes over B x I residuals into three GEMMs
// per time step: [P | Q] = U Z^T, V' = M Z, [G' ; V' D^T] = [V'; D] V'^T.
// Start-up steps (some component not started) run the literal loops instead, which
// keep the exact "is this residual fresh" test of the reference.
// ------------------------------------------------------------------------------------

// ccipca_batch_update, literally, in place on V (K, I): R (B, I) holds the centred
// samples on entry (destroyed). Used while some component has not started.
template <typename T>
void ccipca_batch_explicit(T* V, int64_t ld, int64_t* counts, int64_t K, int64_t I, T* R,
                           int64_t B,
                           const Amnesia<T>& am, T init_tolerance, bool defer_starts) {
  const T tiny = T(kTiny);
  std::vector<T> norms(K), floor(B), coef(B);
  for (int64_t j = 0; j < K; ++j) norms[j] = std::max(std::sqrt(dot(V + j * ld, V + j * ld, I)), tiny);
  for (int64_t b = 0; b < B; ++b) {
    floor[b] = init_tolerance * init_tolerance * dot(R + b * I, R + b * I, I);
  }
  for (int64_t j = 0; j < K; ++j) {
    T* v = V + j * ld;
    if (counts[j] > 0) {
      T w_old, w_new;
      amnesic_weights(T(counts[j] + 1), am, &w_old, &w_new);
      for (int64_t b = 0; b < B; ++b) coef[b] = w_new * dot(R + b * I, v, I) / norms[j];
      for (int64_t i = 0; i < I; ++i) v[i] *= w_old;
      for (int64_t b = 0; b < B; ++b) {
        const T c = coef[b] / T(B);
        const T* r = R + b * I;
#pragma omp simd
        for (int64_t i = 0; i < I; ++i) v[i] += c * r[i];
      }
      counts[j] += 1;
    } else if (!defer_starts) {  // (deferred: Frame::start begins it)
      for (int64_t b = 0; b < B; ++b) {
        const T* r = R + b * I;
        if (dot(r, r, I) > floor[b]) {  // the first stream with a fresh residual
          std::copy(r, r + I, v);
          counts[j] += 1;
          break;
        }
      }
    }
    const T inv = T(1) / std::max(std::sqrt(dot(v, v, I)), tiny);
    for (int64_t b = 0; b < B; ++b) {
      T* r = R + b * I;
      const T a = dot(r, v, I) * inv * inv;
#pragma omp simd
      for (int64_t i = 0; i < I; ++i) r[i] -= a * v[i];
    }
  }
}

// The Gram-form CCIPCA step (all components started). In: G (K, K) = V V^T and
// PQ (B, K + B) = U [V; U]^T. Out: M (K, K + B) with V' = M [V; U]; counts updated.
// It runs in the statistics dtype, like the reference: the subtractions of inner
// products below lose what the reference's subtractions of residual vectors lose.
// The loops are written as axpys over contiguous rows (no horizontal sums: the
// vectors are only B or K long).
template <typename T>
void ccipca_batch_gram(const T* G, const T* PQ, int64_t K, int64_t B, int64_t* counts,
                       const Amnesia<T>& am, T* M, std::vector<T>& work) {
  const int64_t C = K + B;
  work.resize(size_t(B * K * 2 + B * B + 3 * B + 2 * K));
  T* S = work.data();     // (B, K): S[b, k] = r_b^(j) . v_k for k >= j (old v_k)
  T* beta = S + B * K;    // (B, K): deflation coefficients, r_b -= beta v_j'
  T* Qr = beta + B * K;   // (B, B): residual Gram r_b^(j) . r_q^(j)
  T* Qc = Qr + B * B;     // (B,)
  T* rho = Qc + B;        // (B,)
  T* c = rho + B;         // (B,)
  T* X = c + B;           // (K,): v_j' . v_k (k > j)
  T* L = X + K;           // (K,): row j of the deflation coefficients of M
  for (int64_t b = 0; b < B; ++b) {
    std::copy(PQ + b * C, PQ + b * C + K, S + b * K);
    std::copy(PQ + b * C + K, PQ + (b + 1) * C, Qr + b * B);
  }
  std::fill(M, M + K * C, T(0));
  const T tiny = T(kTiny), inv_b = T(1) / T(B);
  for (int64_t j = 0; j < K; ++j) {
    T w_old, w_new;
    amnesic_weights(T(counts[j] + 1), am, &w_old, &w_new);
    const T gjj = G[j * K + j];
    const T nv = std::max(std::sqrt(gjj), tiny);
    T cs = T(0);
    for (int64_t b = 0; b < B; ++b) {
      const T sbj = S[b * K + j];
      c[b] = w_new * sbj / nv;
      cs += c[b] * sbj;
    }
    // Qc = Qr c, as a sum of rows (Qr is symmetric).
    std::fill(Qc, Qc + B, T(0));
    for (int64_t q = 0; q < B; ++q) {
      const T cq = c[q];
      const T* row = Qr + q * B;
#pragma omp simd
      for (int64_t b = 0; b < B; ++b) Qc[b] += cq * row[b];
    }
    T cqc = T(0);
    for (int64_t b = 0; b < B; ++b) cqc += c[b] * Qc[b];
    // v_j' = w_old v_j + (1/B) sum_b c_b r_b^(j); its norm and r_b^(j) . v_j'.
    const T nn = w_old * w_old * gjj + T(2) * w_old * cs * inv_b + cqc * inv_b * inv_b;
    const T nc = std::max(std::sqrt(nn), tiny);
    const T inv2 = T(1) / (nc * nc);
    for (int64_t b = 0; b < B; ++b) {
      rho[b] = w_old * S[b * K + j] + Qc[b] * inv_b;
      beta[b * K + j] = rho[b] * inv2;
    }
    // v_j' . v_k for the later (old) vectors and the coefficients of v_i' (i < j) in
    // v_j', both sums over the streams; then deflate S by beta v_j'.
    const int64_t later = K - j - 1;
    for (int64_t k = j + 1; k < K; ++k) X[k] = w_old * G[j * K + k];
    std::fill(L, L + j, T(0));
    for (int64_t b = 0; b < B; ++b) {
      const T cb = c[b] * inv_b;
      const T* sb = S + b * K + j + 1;
      const T* bb = beta + b * K;
      T* xk = X + j + 1;
#pragma omp simd
      for (int64_t k = 0; k < later; ++k) xk[k] += cb * sb[k];
#pragma omp simd
      for (int64_t i = 0; i < j; ++i) L[i] += cb * bb[i];
    }
    for (int64_t b = 0; b < B; ++b) {
      const T bj = beta[b * K + j];
      T* sb = S + b * K + j + 1;
      const T* xk = X + j + 1;
#pragma omp simd
      for (int64_t k = 0; k < later; ++k) sb[k] -= bj * xk[k];
    }
    // |r - beta v'|^2 terms: Qr -= beta rho^T + rho beta^T - beta beta^T |v'|^2.
    const T f = (T(2) - nn * inv2) * inv2;
    for (int64_t b = 0; b < B; ++b) {
      T* row = Qr + b * B;
      const T fb = f * rho[b];
#pragma omp simd
      for (int64_t q = 0; q < B; ++q) row[q] -= fb * rho[q];
    }
    // Row j of M: v_j' = w_old v_j + sum_b (c_b / B) (u_b - sum_{i<j} beta_bi v_i').
    T* m = M + j * C;
    m[j] = w_old;
    for (int64_t b = 0; b < B; ++b) m[K + b] = c[b] * inv_b;
    for (int64_t i = 0; i < j; ++i) {
      const T lji = L[i];
      const T* mi = M + i * C;
#pragma omp simd
      for (int64_t q = 0; q < C; ++q) m[q] -= lji * mi[q];
    }
    counts[j] += 1;
  }
}

// The largest |u|^2 / sum_j |v_j| (a sample's energy over the variance the components
// hold) for which a parallel-stream step takes the Gram form (incsfa_streams_impl).
constexpr double kGramRange = 1e3;

template <typename T>
void incsfa_streams_impl(const at::Tensor& x, const at::Tensor& is_init, IncSFAState& s,
                         const at::Tensor& base_lr, const IncSFAHyper& h, at::Tensor& out) {
  const int64_t B = x.size(0), steps = x.size(1), I = x.size(2),
                K = s.whitening.vectors.size(0), J = s.mca_weights.size(0), C = K + B;
  const Amnesia<T> am = amnesia_of<T>(h.whitening);
  const T tol = T(h.whitening.init_tolerance);
  const T* xs = x.data_ptr<T>();
  const bool* starts = is_init.defined() && is_init.numel() > 0 ? is_init.data_ptr<bool>()
                                                                 : nullptr;
  T* m = s.whitening.running_mean.data_ptr<T>();
  int64_t* cnt = s.whitening.counts.data_ptr<int64_t>();
  T* prev = s.previous_input.data_ptr<T>();
  bool* has_prev = s.has_previous.data_ptr<bool>();
  int64_t n = s.whitening.n_samples.item<int64_t>();
  const bool collect = out.defined() && out.numel() > 0;
  Frame<T> fr(s.whitening, h.whitening);
  SlowFeatures<T> sf(s, h, am, base_lr);

  // Two (K + 2 B, I) workspaces [V; U; D], swapped every step: V' of one step is
  // written into the other's first K rows; D, the differences of the streams that learn
  // a derivative, follow U so that the eigen rule's frame coordinates of both are one
  // product [U; D] F^T. Rows are padded to 64 bytes on a 64-byte-aligned base, so that
  // every GEMM sees the same memory layout whatever the step or the call (BLAS results
  // may depend on alignment, and a stream cut into calls must give the same bits).
  const int64_t ld = (I + 15) / 16 * 16;
  at::Tensor zbuf = at::zeros({2 * (C + B), ld}, x.options());
  std::vector<T> r(size_t(B * I)), xbar(I), norms(K), scale(K), coords(size_t(2 * B * K));
  // The small matrices the GEMMs read or write, on 64-byte boundaries too.
  AlignedVector<T> G(K * K), PQ(size_t(B * C)), M(size_t(K * C)), proj(size_t(B * K)),
      dproj(size_t(B * K));
  std::vector<T> gwork;
  std::vector<int64_t> learners;
  T* Zc = zbuf.data_ptr<T>();
  T* Zo = Zc + (C + B) * ld;
  T* dcoords = coords.data() + B * K;  // rows B.. of [U; D] F^T
  const T* V0 = s.whitening.vectors.data_ptr<T>();
  for (int64_t j = 0; j < K; ++j) std::copy(V0 + j * I, V0 + (j + 1) * I, Zc + j * ld);
  // rows @ basis^T for rows / basis ld apart, into a (nrows, nbasis) array.
  auto products = [&](T* rows, int64_t nrows, T* basis, int64_t nbasis, T* dst) {
    at::Tensor out = wrap(dst, nrows, nbasis);
    BlasThreads threads(double(nrows) * nbasis * I);
    at::mm_out(out, wrap(rows, nrows, I, ld), wrap(basis, nbasis, I, ld).t());
  };
  // G = V V^T, the same product (same shapes, same aligned layout) at every step and
  // at the start of a call: cutting a stream into calls changes no bit.
  products(Zc, K, Zc, K, G.data());
  for (int64_t t = 0; t < steps; ++t) {
    n += 1;
    // The streams that learn a derivative at this step (their rows of D, in order).
    learners.clear();
    for (int64_t b = 0; b < B; ++b) {
      if (has_prev[b] && !(starts != nullptr && starts[b * steps + t])) learners.push_back(b);
    }
    const int64_t mcount = int64_t(learners.size());
    // One pass over the (B, I) input of the step: U = x (centred below), its sum, the
    // differences D = x - previous and previous = x.
    T* U = Zc + K * ld;
    T* D = Zc + C * ld;
    std::fill(xbar.begin(), xbar.end(), T(0));
    for (int64_t b = 0, q = 0; b < B; ++b) {
      const T* __restrict xb = xs + (b * steps + t) * I;
      T* __restrict ub = U + b * ld;
      T* __restrict pb = prev + b * I;
      T* __restrict db = (q < mcount && learners[q] == b) ? D + (q++) * ld : nullptr;
      if (db != nullptr) {
#pragma omp simd
        for (int64_t i = 0; i < I; ++i) db[i] = xb[i] - pb[i];
      }
#pragma omp simd
      for (int64_t i = 0; i < I; ++i) {
        ub[i] = xb[i];
        xbar[i] += xb[i];
        pb[i] = xb[i];
      }
      has_prev[b] = true;
    }
    if (h.whitening.center) {
      T w_old, w_new;
      amnesic_weights(T(n), am, &w_old, &w_new);
      for (int64_t i = 0; i < I; ++i) m[i] = m[i] * w_old + w_new * (xbar[i] / T(B));
    }
    T spread = T(0);  // the largest |u_b|^2 of the step
    for (int64_t b = 0; b < B; ++b) {
      T* __restrict ub = U + b * ld;
#pragma omp simd
      for (int64_t i = 0; i < I; ++i) ub[i] -= m[i];
      spread = std::max(spread, sumsq(ub, I));
    }
    // The Gram form gets the residuals' norms as differences of inner products: exact in
    // exact arithmetic, but a sample orders of magnitude above what the components hold
    // loses the small residuals to cancellation (NaN norms at a 1e6 spike among unit
    // samples in float32). Such steps take the explicit per-component path.
    T captured = T(0);
    for (int64_t j = 0; j < K; ++j) captured += std::sqrt(std::max(G[j * K + j], T(0)));
    const bool all_started = *std::min_element(cnt, cnt + K) > 0;
    bool outputs_from_gram = false;
    if (all_started && spread <= T(kGramRange) * captured) {
      products(U, B, Zc, C, PQ.data());  // (B, K + B): [P | Q]
      ccipca_batch_gram(G.data(), PQ.data(), K, B, cnt, am, M.data(), gwork);
      at::Tensor dst = wrap(Zo, K, I, ld);
      BlasThreads threads(double(K) * C * I);
      at::mm_out(dst, wrap(M.data(), K, C), wrap(Zc, C, I, ld));
      outputs_from_gram = true;
    } else {
      for (int64_t j = 0; j < K; ++j) std::copy(Zc + j * ld, Zc + j * ld + I, Zo + j * ld);
      for (int64_t b = 0; b < B; ++b) std::copy(U + b * ld, U + b * ld + I, r.data() + b * I);
      const bool defer = fr.track && cnt[K - 1] == 0;
      ccipca_batch_explicit(Zo, ld, cnt, K, I, r.data(), B, am, tol, defer);
      // Each stream in turn with something new against the frame (grown by the starts
      // before it) starts a component.
      const T mean_sq = defer ? sumsq(m, I) : T(0);
      for (int64_t b = 0; defer && b < B; ++b) {
        fr.start(Zo, ld, cnt, norms.data(), U + b * ld, sumsq(U + b * ld, I), tol, mean_sq, n);
      }
    }
    const Reframe<T> reframe = fr.step(n, Zo, ld, cnt, norms.data());
    if (reframe.done) outputs_from_gram = false;
    products(Zo, K, Zo, K, G.data());  // G' for the next step; its diagonal: the norms
    for (int64_t j = 0; j < K; ++j) norms[j] = std::sqrt(std::max(G[j * K + j], T(0)));
    if (mcount > 0 && !h.eigen()) {  // the whitened derivative feeds CIMCA only
      at::Tensor dst = wrap(dproj.data(), mcount, K);
      BlasThreads threads(double(mcount) * K * I);
      at::mm_out(dst, wrap(D, mcount, I, ld), wrap(Zo, K, I, ld).t());  // D V'^T
    }
    if (collect) {
      if (outputs_from_gram) {
        // U V'^T = [P | Q] M^T, no pass over I.
        at::Tensor dst = wrap(proj.data(), B, K);
        BlasThreads threads(double(B) * C * K);
        at::mm_out(dst, wrap(PQ.data(), B, C), wrap(M.data(), K, C).t());
      } else {
        products(U, B, Zo, K, proj.data());
      }
    }
    if (fr.framed) {  // CCIPCA._finish_step: the B samples in the frame's coordinates
      // (and, for the eigen rule, the derivatives: [U; D] F^T in one product)
      fr.coordinates(U, h.eigen() ? B + mcount : B, ld, coords.data());
      fr.add(coords.data(), B, am, n);
    }
    sf.step(reframe, n, norms.data(), dproj.data(), dcoords, mcount, fr, scale.data());
    if (collect) sf.outputs(scale.data(), proj.data(), B, out.data_ptr<T>() + t * J, steps * J);
    std::swap(Zc, Zo);
  }
  T* V = s.whitening.vectors.data_ptr<T>();
  for (int64_t j = 0; j < K; ++j) std::copy(Zc + j * ld, Zc + j * ld + I, V + j * I);
  s.whitening.n_samples.fill_(n);
  sf.store(s);
  fr.finish();
}

void incsfa_streams_loop(const at::Tensor& x, const at::Tensor& is_init,
                         const std::vector<at::Tensor>& state, const at::Tensor& base_lr,
                         const IncSFAHyper& h, at::Tensor out) {
  TORCH_CHECK(x.dim() == 3, "torch_incsfa native: expected (B, T, I) input");
  check_cpu_contiguous(x, "x");
  IncSFAState s = incsfa_state(state, x.scalar_type());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "incsfa_streams_loop", [&] {
    incsfa_streams_impl<scalar_t>(x, is_init, s, base_lr, h, out);
  });
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // The hyperparameters, read by name once per distinct record (_native.py keeps the
  // parsed ones): a loop call takes the parsed record, not the table, because
  // converting and checking ~15 named entries each call added up, and the layers are
  // called sample by sample.
  pybind11::class_<CCIPCAHyper>(m, "CCIPCAHyper");
  pybind11::class_<IncSFAHyper>(m, "IncSFAHyper");
  m.def("ccipca_hyper", &ccipca_hyper, "CCIPCAHyper.native()'s table, read and checked");
  m.def("incsfa_hyper", &incsfa_hyper, "IncSFAHyper.native()'s table, read and checked");
  m.def("ccipca_loop", &ccipca_loop, "CCIPCA._learn over a chunk (in place)");
  m.def("incsfa_loop", &incsfa_loop, "IncSFA._learn over a chunk of one stream (in place)");
  m.def("incsfa_fields_loop", &incsfa_fields_loop,
        "IncSFA._learn of F independent layers over their chunks (in place)");
  m.def("incsfa_streams_loop", &incsfa_streams_loop,
        "IncSFA._learn over a chunk of B parallel streams (in place)");
  // The order of the state lists: state.py's names (state_dict keys).
  m.attr("CCIPCA_STATE") = pybind11::cast(ccipca_state_names());
  m.attr("INCSFA_STATE") = pybind11::cast(incsfa_state_names());
}
