// Point-to-point ICP with the effective defaults of the PCL 1.8 IterativeClosestPoint that
// vid2depth's op ran (spec section 6), written without PCL: our kd-tree (icp_kdtree.h) for the
// exact nearest neighbours and a closed-form SVD (Kabsch / Umeyama without scale) estimation.
//
// Per batch item:
//   p' = M(ego) p with M = Translation(t) * AngleAxis(rx, X) * AngleAxis(ry, Y) * AngleAxis(rz, Z);
//   F = identity; repeat: match every finite point of F p' to its nearest finite point of q
//   (no distance limit); fewer than 3 matches aborts; estimate the rigid increment T that best
//   maps the matched source points onto their matches; F = T F; stop after 10 increments, or
//   when T is exactly the identity (PCL's transformation epsilon 0), or when the mean squared
//   match distance changed by less than 1e-12 from the previous iteration;
//   residual_i = q[match_i] - F p'_i for the matches of the last search (found before the last
//   increment), 0 for points without a match; transform = (F's translation, Euler angles of F's
//   rotation by the chosen decomposition).
//
// The batch runs on a caller-supplied parallel-for (TensorFlow's worker threads in the op) in
// lock step: each iteration is one parallel pass over fixed-size chunks of the source points of
// every item still iterating, so one item, or two, still keeps every thread busy. Each chunk
// writes its own partial sums and the sums are reduced in chunk order, so the result does not
// depend on the number of threads.
//
// Arithmetic: the nearest-neighbour search runs in the op's type T (float like PCL's PointXYZ,
// or double); the centroids, cross-covariance, SVD, the composed F and the residuals are
// computed in double. PCL estimates in float (Scalar = float) and re-rounds the moved cloud to
// float every iteration; on a 61,440-point depth-map pair that moves its result by up to ~1e-4
// from the exact arithmetic (PCL built with Scalar = double agrees with this code to ~3e-7),
// so the difference is PCL's rounding, not a different algorithm.
#ifndef VID2DEPTH_INDOOR_OPS_ICP_ALIGN_H_
#define VID2DEPTH_INDOOR_OPS_ICP_ALIGN_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <limits>
#include <vector>

#include "Eigen/Core"
#include "Eigen/Geometry"
#include "Eigen/SVD"
#include "vid2depth_indoor/ops/icp_kdtree.h"

namespace vid2depth_icp {

enum class Decomposition {
  // vid2depth's read-back: column-normalise R, then rx = atan2(R21, R22),
  // ry = atan2(-R20, hypot(R21, R22)), rz = atan2(R10, R00). These formulas invert
  // Rz * Ry * Rx, not the Rx * Ry * Rz of the composition: exact only near the identity.
  kOriginal,
  // The exact inverse of the composition R = Rx(rx) * Ry(ry) * Rz(rz).
  kExact,
};

// Why an item stopped iterating (PCL's convergence states, for tests and diagnostics).
enum class StopReason {
  kIterations = 0,       // Reached max_iterations.
  kTransform = 1,        // The increment was exactly the identity.
  kAbsoluteMse = 2,      // |MSE - previous MSE| < mse_threshold_absolute.
  kNoCorrespondences = 3,  // Fewer than min_correspondences matches: aborted.
};

struct IcpOptions {
  int max_iterations = 10;               // PCL's max_iterations_ default.
  double mse_threshold_absolute = 1e-12;  // DefaultConvergenceCriteria's absolute MSE default.
  int64_t min_correspondences = 3;       // Registration's min_number_correspondences_.
  int64_t chunk_size = 1024;             // Source points per parallel work unit.
};

struct ItemReport {
  int iterations = 0;
  StopReason reason = StopReason::kIterations;
};

// Runs fn(i) for every i in [0, n), in any order and on any threads, and returns when all ran.
using ParallelFor = std::function<void(int64_t n, const std::function<void(int64_t)>& fn)>;

// M(ego) for ego = [tx, ty, tz, rx, ry, rz]: Translation(t) * Rx(rx) * Ry(ry) * Rz(rz).
inline Eigen::Matrix4d ComposeEgoMotion(const double* ego) {
  Eigen::Affine3d m = Eigen::Translation3d(ego[0], ego[1], ego[2]) *
                      Eigen::AngleAxisd(ego[3], Eigen::Vector3d::UnitX()) *
                      Eigen::AngleAxisd(ego[4], Eigen::Vector3d::UnitY()) *
                      Eigen::AngleAxisd(ego[5], Eigen::Vector3d::UnitZ());
  return m.matrix();
}

// [tx, ty, tz, rx, ry, rz] of a 4x4 transform by the chosen decomposition.
inline void DecomposeTransform(const Eigen::Matrix4d& f, Decomposition decomposition,
                               double* out) {
  out[0] = f(0, 3);
  out[1] = f(1, 3);
  out[2] = f(2, 3);
  // Column normalisation: the original's scale removal (a no-op on a rigid F up to rounding).
  Eigen::Matrix3d r = f.topLeftCorner<3, 3>();
  for (int c = 0; c < 3; ++c) {
    const double norm = r.col(c).norm();
    if (norm > 0) r.col(c) /= norm;
  }
  if (decomposition == Decomposition::kOriginal) {
    out[3] = std::atan2(r(2, 1), r(2, 2));
    out[4] = std::atan2(-r(2, 0), std::sqrt(r(2, 1) * r(2, 1) + r(2, 2) * r(2, 2)));
    out[5] = std::atan2(r(1, 0), r(0, 0));
    return;
  }
  // R = Rx(a) Ry(b) Rz(c) has R02 = sin b, R12 = -sin a cos b, R22 = cos a cos b,
  // R01 = -cos b sin c, R00 = cos b cos c.
  const double cos_b = std::sqrt(r(1, 2) * r(1, 2) + r(2, 2) * r(2, 2));
  out[4] = std::atan2(r(0, 2), cos_b);
  if (cos_b > 1e-12) {
    out[3] = std::atan2(-r(1, 2), r(2, 2));
    out[5] = std::atan2(-r(0, 1), r(0, 0));
  } else {
    // Gimbal lock: only rx +- rz is determined; report it all as rx.
    const double sin_b = r(0, 2) > 0 ? 1.0 : -1.0;
    out[3] = std::atan2(sin_b * r(1, 0), r(1, 1));
    out[5] = 0.0;
  }
}

namespace internal {

// Sums over one chunk of matched pairs (s, t), coordinates relative to per-item anchors so that
// the cross-covariance does not cancel catastrophically.
struct ChunkSums {
  double count = 0;
  double dist2 = 0;
  double s[3] = {0, 0, 0};
  double t[3] = {0, 0, 0};
  double st[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
};

template <typename T>
struct ItemState {
  KdTree<T> tree;
  std::vector<T> source;         // p' = M p, [n_p * 3].
  std::vector<int32_t> match;    // Tree slot of each source point's match, -1 = none.
  std::vector<ChunkSums> sums;   // One per chunk.
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();  // F.
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
  Eigen::Vector3d anchor_s = Eigen::Vector3d::Zero();
  Eigen::Vector3d anchor_t = Eigen::Vector3d::Zero();
  double previous_mse = std::numeric_limits<double>::max();
  bool active = true;
  ItemReport report;
};

template <typename T>
inline bool IsFinite3(const T* v) {
  return std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]);
}

}  // namespace internal

// Aligns `batch` pairs of clouds.
//   p: [batch, n_p, 3] source clouds; ego: [batch, 6]; q: [batch, n_q, 3] target clouds.
//   transform_out: [batch, 6]; residual_out: [batch, n_p, 3]; reports: [batch] or nullptr.
template <typename T>
void AlignBatch(int64_t batch, const T* p, int64_t n_p, const T* ego, const T* q, int64_t n_q,
                Decomposition decomposition, const IcpOptions& options,
                const ParallelFor& parallel_for, T* transform_out, T* residual_out,
                ItemReport* reports) {
  using internal::ChunkSums;
  using internal::IsFinite3;
  using internal::ItemState;
  if (batch <= 0) return;
  const int64_t chunk = std::max<int64_t>(1, options.chunk_size);
  const int64_t chunks_per_item = n_p > 0 ? (n_p + chunk - 1) / chunk : 0;
  std::vector<ItemState<T>> items(batch);

  // Set-up: p' and the target tree of every item.
  parallel_for(batch, [&](int64_t b) {
    ItemState<T>& item = items[b];
    double ego_d[6];
    for (int k = 0; k < 6; ++k) ego_d[k] = static_cast<double>(ego[6 * b + k]);
    const Eigen::Matrix4d m = ComposeEgoMotion(ego_d);
    const T* pb = p + 3 * n_p * b;
    item.source.resize(3 * n_p);
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
    int64_t finite = 0;
    for (int64_t i = 0; i < n_p; ++i) {
      const Eigen::Vector3d x(pb[3 * i], pb[3 * i + 1], pb[3 * i + 2]);
      const Eigen::Vector3d y = m.topLeftCorner<3, 3>() * x + m.topRightCorner<3, 1>();
      for (int d = 0; d < 3; ++d) item.source[3 * i + d] = static_cast<T>(y[d]);
      if (IsFinite3(&item.source[3 * i])) {
        sum += y;
        ++finite;
      }
    }
    if (finite > 0) item.anchor_s = sum / static_cast<double>(finite);
    const T* qb = q + 3 * n_q * b;
    item.tree.Build(qb, n_q);
    sum.setZero();
    finite = 0;
    for (int64_t i = 0; i < n_q; ++i) {
      if (IsFinite3(qb + 3 * i)) {
        sum += Eigen::Vector3d(qb[3 * i], qb[3 * i + 1], qb[3 * i + 2]);
        ++finite;
      }
    }
    if (finite > 0) item.anchor_t = sum / static_cast<double>(finite);
    item.match.assign(n_p, -1);
    item.sums.assign(chunks_per_item, ChunkSums());
  });

  std::vector<int64_t> work;  // Active (item, chunk) units, item * chunks_per_item + chunk.
  for (int iteration = 0;; ++iteration) {
    work.clear();
    for (int64_t b = 0; b < batch; ++b) {
      if (!items[b].active) continue;
      for (int64_t c = 0; c < chunks_per_item; ++c) work.push_back(b * chunks_per_item + c);
    }
    if (work.empty()) {
      // Items with no source points at all: PCL finds no correspondences and aborts.
      for (int64_t b = 0; b < batch; ++b) {
        if (items[b].active) {
          items[b].active = false;
          items[b].report.reason = StopReason::kNoCorrespondences;
        }
      }
      break;
    }
    const bool first = iteration == 0;
    // Correspondence search over F p', with the per-chunk sums for the estimation.
    parallel_for(static_cast<int64_t>(work.size()), [&](int64_t w) {
      const int64_t b = work[w] / chunks_per_item;
      const int64_t c = work[w] % chunks_per_item;
      ItemState<T>& item = items[b];
      const int64_t begin = c * chunk, end = std::min(n_p, begin + chunk);
      const Eigen::Matrix3d& r = item.rotation;
      const Eigen::Vector3d& tr = item.translation;
      const bool same_grid = n_p == n_q;
      ChunkSums sums;
      int32_t last = -1;
      for (int64_t i = begin; i < end; ++i) {
        const T* src = &item.source[3 * i];
        if (!IsFinite3(src)) {
          item.match[i] = -1;  // No correspondence, as PCL for a non-finite point.
          continue;
        }
        const Eigen::Vector3d x(src[0], src[1], src[2]);
        const Eigen::Vector3d y = r * x + tr;
        const T qx = static_cast<T>(y[0]), qy = static_cast<T>(y[1]), qz = static_cast<T>(y[2]);
        // Warm start: last iteration's match; on the first search the same pixel of an
        // organised pair of the same size, or the previous query's match.
        int32_t hint = item.match[i];
        if (first) {
          hint = same_grid ? item.tree.PositionOf(i) : -1;
          if (last >= 0 && (hint < 0 || item.tree.Distance2(qx, qy, qz, last) <
                                            item.tree.Distance2(qx, qy, qz, hint))) {
            hint = last;
          }
        }
        T d2;
        // The first search's hints are guesses, relocated when they miss: on an untrained
        // network's clouds (bench_train's step) the first search takes 40% less time, on real
        // depth (TUM) it is the same within the noise (8%); the results are bit-identical.
        const int32_t pos = item.tree.Nearest(qx, qy, qz, hint, &d2, /*relocate=*/first);
        item.match[i] = pos;
        if (pos < 0) continue;
        last = pos;
        const double s[3] = {static_cast<double>(qx) - item.anchor_s[0],
                             static_cast<double>(qy) - item.anchor_s[1],
                             static_cast<double>(qz) - item.anchor_s[2]};
        const double t[3] = {static_cast<double>(item.tree.X(pos)) - item.anchor_t[0],
                             static_cast<double>(item.tree.Y(pos)) - item.anchor_t[1],
                             static_cast<double>(item.tree.Z(pos)) - item.anchor_t[2]};
        sums.count += 1;
        sums.dist2 += static_cast<double>(d2);
        for (int u = 0; u < 3; ++u) {
          sums.s[u] += s[u];
          sums.t[u] += t[u];
          for (int v = 0; v < 3; ++v) sums.st[3 * u + v] += s[u] * t[v];
        }
      }
      item.sums[c] = sums;
    });

    // Estimation and convergence, per item (a 3x3 SVD: cheap).
    for (int64_t b = 0; b < batch; ++b) {
      ItemState<T>& item = items[b];
      if (!item.active) continue;
      ChunkSums total;
      for (const ChunkSums& s : item.sums) {
        total.count += s.count;
        total.dist2 += s.dist2;
        for (int u = 0; u < 3; ++u) {
          total.s[u] += s.s[u];
          total.t[u] += s.t[u];
        }
        for (int u = 0; u < 9; ++u) total.st[u] += s.st[u];
      }
      if (total.count < static_cast<double>(options.min_correspondences)) {
        item.active = false;
        item.report.reason = StopReason::kNoCorrespondences;
        continue;
      }
      const double n = total.count;
      const Eigen::Vector3d mean_s(total.s[0] / n, total.s[1] / n, total.s[2] / n);
      const Eigen::Vector3d mean_t(total.t[0] / n, total.t[1] / n, total.t[2] / n);
      Eigen::Matrix3d h;  // sum (s - mean_s)(t - mean_t)^T.
      for (int u = 0; u < 3; ++u) {
        for (int v = 0; v < 3; ++v) h(u, v) = total.st[3 * u + v] - n * mean_s[u] * mean_t[v];
      }
      Eigen::JacobiSVD<Eigen::Matrix3d> svd(h, Eigen::ComputeFullU | Eigen::ComputeFullV);
      Eigen::Matrix3d v = svd.matrixV();
      // A reflection is never a rigid motion: flip the axis of the smallest singular value.
      if (svd.matrixU().determinant() * v.determinant() < 0) v.col(2) *= -1.0;
      const Eigen::Matrix3d dr = v * svd.matrixU().transpose();
      const Eigen::Vector3d dt = (mean_t + item.anchor_t) - dr * (mean_s + item.anchor_s);
      item.rotation = dr * item.rotation;
      item.translation = dr * item.translation + dt;
      ++item.report.iterations;
      // DefaultConvergenceCriteria, in its order.
      if (item.report.iterations >= options.max_iterations) {
        item.active = false;
        item.report.reason = StopReason::kIterations;
        continue;
      }
      const double cos_angle = 0.5 * (dr(0, 0) + dr(1, 1) + dr(2, 2) - 1.0);
      if (cos_angle >= 1.0 && dt.squaredNorm() <= 0.0) {
        item.active = false;
        item.report.reason = StopReason::kTransform;
        continue;
      }
      const double mse = total.dist2 / n;
      if (std::fabs(mse - item.previous_mse) < options.mse_threshold_absolute) {
        item.active = false;
        item.report.reason = StopReason::kAbsoluteMse;
        continue;
      }
      item.previous_mse = mse;
    }
  }

  // Outputs: transform by decomposition, residual from the last search's matches.
  for (int64_t b = 0; b < batch; ++b) {
    Eigen::Matrix4d f = Eigen::Matrix4d::Identity();
    f.topLeftCorner<3, 3>() = items[b].rotation;
    f.topRightCorner<3, 1>() = items[b].translation;
    double out[6];
    DecomposeTransform(f, decomposition, out);
    for (int k = 0; k < 6; ++k) transform_out[6 * b + k] = static_cast<T>(out[k]);
    if (reports != nullptr) reports[b] = items[b].report;
  }
  if (chunks_per_item == 0) return;
  parallel_for(batch * chunks_per_item, [&](int64_t w) {
    const int64_t b = w / chunks_per_item;
    const int64_t c = w % chunks_per_item;
    const ItemState<T>& item = items[b];
    const int64_t begin = c * chunk, end = std::min(n_p, begin + chunk);
    T* res = residual_out + 3 * n_p * b;
    for (int64_t i = begin; i < end; ++i) {
      const int32_t pos = item.match[i];
      if (pos < 0) {
        res[3 * i] = res[3 * i + 1] = res[3 * i + 2] = T(0);
        continue;
      }
      const T* src = &item.source[3 * i];
      const Eigen::Vector3d x(src[0], src[1], src[2]);
      const Eigen::Vector3d y = item.rotation * x + item.translation;
      res[3 * i] = static_cast<T>(static_cast<double>(item.tree.X(pos)) - y[0]);
      res[3 * i + 1] = static_cast<T>(static_cast<double>(item.tree.Y(pos)) - y[1]);
      res[3 * i + 2] = static_cast<T>(static_cast<double>(item.tree.Z(pos)) - y[2]);
    }
  });
}

}  // namespace vid2depth_icp

#endif  // VID2DEPTH_INDOOR_OPS_ICP_ALIGN_H_
