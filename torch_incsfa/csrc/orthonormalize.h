// ccipca.orthonormalize on the rows of CCIPCA's vectors: Cholesky QR, with classical
// Gram-Schmidt as its fallback. One of the headers of the translation unit stream.cpp (see
// there).
#pragma once

#include "common.h"

namespace {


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
// fraction (K): each unit row's share new against the rows before it.
template <typename T>
void gram_schmidt_rows(T* __restrict V, int64_t K, int64_t I, int64_t ld, T* __restrict units,
                       T* __restrict coef, double* fraction) {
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
    fraction[j] = j == 0 ? 1.0 : double(left) / std::max(double(length), kTiny);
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
// (degenerate rows), Gram-Schmidt takes over. units is a (K, I) scratch; fraction (K)
// receives linalg.orthonormal_rows' fractions (L_jj: the unit row's share new against
// the rows before it).
//
// Cholesky QR's rounding error grows like eps / L_jj^2, so it only runs while every
// row keeps at least sqrt(kCholeskyFloor) = 30% of its length away from the rows before
// it (the steady state, where L_jj ~ 1); nearly dependent rows take the Gram-Schmidt
// path, whose error grows like eps / L_jj only.
constexpr double kCholeskyFloor = 0.09;
template <typename T>
void orthonormalize_rows(T* __restrict V, int64_t K, int64_t I, int64_t ld,
                         T* __restrict units, T* __restrict coef, double* fraction) {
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
    gram_schmidt_rows(V, K, I, ld, units, coef, fraction);
    return;
  }
  for (int64_t j = 0; j < K; ++j) fraction[j] = L[j * K + j];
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

}  // namespace
