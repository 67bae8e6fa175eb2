// The `Icp` TensorFlow op: vid2depth's ICP op (spec section 6) on our own kd-tree and SVD
// estimation (icp_align.h) instead of PCL, so it builds from setup.py with TensorFlow's headers
// alone. Same interface as the original: inputs p, ego_motion, q; outputs transform, residual;
// attr T in {float, double}; plus attr `decomposition` ('original' | 'exact') for how the
// rotation of the result is read back as Euler angles. The gradient is registered in Python
// (vid2depth_indoor/ops/icp.py).
#include <cstdint>
#include <functional>
#include <string>

#include "absl/strings/str_cat.h"
#include "tensorflow/core/framework/op.h"
#include "tensorflow/core/framework/op_kernel.h"
#include "tensorflow/core/framework/shape_inference.h"
#include "tensorflow/core/framework/tensor_shape.h"
#include "tensorflow/core/util/work_sharder.h"
#include "vid2depth_indoor/ops/icp_align.h"
#include "vid2depth_indoor/ops/version_stamp.h"

VID2DEPTH_TF_VERSION_STAMP(icp)

namespace vid2depth_icp {
namespace {

using ::tensorflow::DEVICE_CPU;
using ::tensorflow::OpKernel;
using ::tensorflow::OpKernelConstruction;
using ::tensorflow::OpKernelContext;
using ::tensorflow::Tensor;
using ::tensorflow::TensorShape;
using ::tensorflow::shape_inference::DimensionHandle;
using ::tensorflow::shape_inference::InferenceContext;
using ::tensorflow::shape_inference::ShapeHandle;

constexpr int kTransformSize = 6;  // tx, ty, tz, rx, ry, rz.

// Static checks where the shapes are known; the kernel repeats them on the real tensors.
absl::Status IcpShape(InferenceContext* c) {
  ShapeHandle p = c->input(0);
  ShapeHandle ego = c->input(1);
  ShapeHandle q = c->input(2);
  TF_RETURN_IF_ERROR(c->WithRankAtLeast(p, 3, &p));
  TF_RETURN_IF_ERROR(c->WithRankAtMost(p, 4, &p));
  TF_RETURN_IF_ERROR(c->WithRankAtLeast(q, 3, &q));
  TF_RETURN_IF_ERROR(c->WithRankAtMost(q, 4, &q));
  TF_RETURN_IF_ERROR(c->WithRank(ego, 2, &ego));
  DimensionHandle unused;
  TF_RETURN_IF_ERROR(c->WithValue(c->Dim(ego, 1), kTransformSize, &unused));
  DimensionHandle batch = c->Dim(ego, 0);
  if (c->RankKnown(p)) {
    TF_RETURN_IF_ERROR(c->WithValue(c->Dim(p, c->Rank(p) - 1), 3, &unused));
    TF_RETURN_IF_ERROR(c->Merge(batch, c->Dim(p, 0), &batch));
  }
  if (c->RankKnown(q)) {
    TF_RETURN_IF_ERROR(c->WithValue(c->Dim(q, c->Rank(q) - 1), 3, &unused));
    TF_RETURN_IF_ERROR(c->Merge(batch, c->Dim(q, 0), &batch));
  }
  if (c->RankKnown(p) && c->RankKnown(q) && c->Rank(p) != c->Rank(q)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "Icp: p and q must have the same rank (got ", c->Rank(p), " and ", c->Rank(q), ")"));
  }
  c->set_output(0, c->MakeShape({batch, kTransformSize}));
  c->set_output(1, c->input(0));
  return absl::OkStatus();
}

}  // namespace

REGISTER_OP("Icp")
    .Attr("T: {float, double}")
    .Attr("decomposition: {'original', 'exact'} = 'original'")
    .Input("p: T")
    .Input("ego_motion: T")
    .Input("q: T")
    .Output("transform: T")
    .Output("residual: T")
    .SetShapeFn(IcpShape)
    .Doc(R"doc(
Aligns a moved source cloud to a target cloud with point-to-point ICP (vid2depth's op).

p: [B, N, 3] or organised [B, H, W, 3] source cloud, before ego_motion is applied.
ego_motion: [B, 6] [tx, ty, tz, rx, ry, rz]; p is moved by
  M = Translation(t) * AngleAxis(rx, X) * AngleAxis(ry, Y) * AngleAxis(rz, Z) first.
q: target cloud of the same rank as p, any number of points.
transform: [B, 6] [tx, ty, tz, rx, ry, rz] of the ICP correction F that aligns M p to q.
residual: same shape as p: q[match_i] - F M p_i for the last iteration's matches, 0 where a
  point has no match (non-finite points).
decomposition: 'original' reads the rotation back with vid2depth's formulas (which invert
  Rz.Ry.Rx: exact only near the identity); 'exact' inverts the Rx.Ry.Rz composition.
)doc");

template <typename T>
class IcpOp : public OpKernel {
 public:
  explicit IcpOp(OpKernelConstruction* context) : OpKernel(context) {
    std::string decomposition;
    OP_REQUIRES_OK(context, context->GetAttr("decomposition", &decomposition));
    decomposition_ = decomposition == "exact" ? Decomposition::kExact : Decomposition::kOriginal;
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& p = context->input(0);
    const Tensor& ego = context->input(1);
    const Tensor& q = context->input(2);
    const int rank = p.dims();
    OP_REQUIRES(context, rank == 3 || rank == 4,
                absl::InvalidArgumentError(absl::StrCat(
                    "Icp: p must be [B, N, 3] or [B, H, W, 3], got shape ",
                    p.shape().DebugString())));
    OP_REQUIRES(context, q.dims() == rank,
                absl::InvalidArgumentError(absl::StrCat(
                    "Icp: q must have the rank of p (", rank, "), got shape ",
                    q.shape().DebugString())));
    OP_REQUIRES(context, p.dim_size(rank - 1) == 3 && q.dim_size(rank - 1) == 3,
                absl::InvalidArgumentError(absl::StrCat(
                    "Icp: the last dimension of p and q must be 3 (x, y, z), got p ",
                    p.shape().DebugString(), " and q ", q.shape().DebugString())));
    const int64_t batch = p.dim_size(0);
    OP_REQUIRES(context,
                ego.dims() == 2 && ego.dim_size(0) == batch && ego.dim_size(1) == kTransformSize,
                absl::InvalidArgumentError(absl::StrCat(
                    "Icp: ego_motion must be [B, 6] with B = ", batch, " (the batch of p), got ",
                    ego.shape().DebugString())));
    OP_REQUIRES(context, q.dim_size(0) == batch,
                absl::InvalidArgumentError(absl::StrCat(
                    "Icp: p and q must have the same batch size, got ", p.shape().DebugString(),
                    " and ", q.shape().DebugString())));
    const int64_t n_p = batch > 0 ? p.NumElements() / (3 * batch) : 0;
    const int64_t n_q = batch > 0 ? q.NumElements() / (3 * batch) : 0;
    // Tree slots and match indices are 32-bit.
    OP_REQUIRES(context, n_p < (int64_t{1} << 30) && n_q < (int64_t{1} << 30),
                absl::InvalidArgumentError("Icp: clouds of 2^30 points or more are not supported"));

    Tensor* transform = nullptr;
    Tensor* residual = nullptr;
    OP_REQUIRES_OK(context,
                   context->allocate_output(0, TensorShape({batch, kTransformSize}), &transform));
    OP_REQUIRES_OK(context, context->allocate_output(1, p.shape(), &residual));
    if (batch == 0) return;

    const auto* threads = context->device()->tensorflow_cpu_worker_threads();
    // Each unit (one item's set-up, one chunk of queries) costs tens of microseconds or more;
    // Shard splits them over the pool, or runs them inline for a single unit.
    const ParallelFor parallel_for = [threads](int64_t n,
                                               const std::function<void(int64_t)>& fn) {
      ::tensorflow::Shard(threads->num_threads, threads->workers, n, /*cost_per_unit=*/1000000,
                          [&fn](int64_t begin, int64_t end) {
                            for (int64_t i = begin; i < end; ++i) fn(i);
                          });
    };
    IcpOptions options;
    AlignBatch<T>(batch, p.flat<T>().data(), n_p, ego.flat<T>().data(), q.flat<T>().data(), n_q,
                  decomposition_, options, parallel_for, transform->flat<T>().data(),
                  residual->flat<T>().data(), /*reports=*/nullptr);
  }

 private:
  Decomposition decomposition_;
};

REGISTER_KERNEL_BUILDER(Name("Icp").Device(DEVICE_CPU).TypeConstraint<float>("T"), IcpOp<float>);
REGISTER_KERNEL_BUILDER(Name("Icp").Device(DEVICE_CPU).TypeConstraint<double>("T"),
                        IcpOp<double>);

}  // namespace vid2depth_icp
