// The 3x3 VALID box filter of SSIM (vid2depth's slim.avg_pool2d(x, 3, 1, 'VALID')) and its
// gradient, as two CPU ops of the `filters` library (vid2depth_indoor/ops/filters.py:
// box_filter3). Without oneDNN (TensorFlow's choice on AVX2-only CPUs, and cpu_path's at small
// sizes) TensorFlow runs the depthwise convolution that stood in for the pool, and its input
// gradient, through Eigen at a small fraction of memory speed; these loops are separable
// (three rows summed, then three columns) and split the output rows over the worker threads.
//
//   BoxFilter3x3: y[b, i, j, c] = (1/9) sum_{u, v in 0..2} x[b, i + u, j + v, c]
//   BoxFilter3x3Grad: dx[b, i, j, c] = (1/9) sum of dy[b, i - u, j - v, c] over the u, v in
//     0..2 that index dy (its transpose: each input pixel gets a ninth of every window's
//     gradient it belongs to).
// The sums are in float (T) in a fixed order, independent of the thread count.
#include <algorithm>
#include <cstdint>
#include <functional>
#include <vector>

#include "tensorflow/core/framework/op.h"
#include "tensorflow/core/framework/op_kernel.h"
#include "tensorflow/core/framework/shape_inference.h"
#include "tensorflow/core/framework/tensor_shape.h"
#include "tensorflow/core/util/work_sharder.h"

namespace vid2depth_indoor {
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

// Rows per work unit are sized so a unit costs about this many element operations.
constexpr int64_t kCostPerRowElement = 6;

inline void ShardRows(OpKernelContext* context, int64_t rows, int64_t row_elements,
               const std::function<void(int64_t, int64_t)>& fn) {
  const auto* threads = context->device()->tensorflow_cpu_worker_threads();
  ::tensorflow::Shard(threads->num_threads, threads->workers, rows,
                      kCostPerRowElement * row_elements, fn);
}

template <typename T>
class BoxFilter3x3Op : public OpKernel {
 public:
  explicit BoxFilter3x3Op(OpKernelConstruction* context) : OpKernel(context) {}

  void Compute(OpKernelContext* context) override {
    const Tensor& input = context->input(0);
    OP_REQUIRES(context, input.dims() == 4 && input.dim_size(1) >= 3 && input.dim_size(2) >= 3,
                ::tensorflow::errors::InvalidArgument(
                    "BoxFilter3x3: x must be [B, H, W, C] with H, W >= 3, got shape ",
                    input.shape().DebugString()));
    const int64_t batch = input.dim_size(0), h = input.dim_size(1), w = input.dim_size(2),
                  c = input.dim_size(3);
    const int64_t oh = h - 2, ow = w - 2;
    Tensor* output = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, TensorShape({batch, oh, ow, c}),
                                                     &output));
    if (output->NumElements() == 0) return;
    const T* x = input.flat<T>().data();
    T* y = output->flat<T>().data();
    const int64_t in_row = w * c, out_row = ow * c;
    const T ninth = T(1) / T(9);
    ShardRows(context, batch * oh, in_row, [&](int64_t begin, int64_t end) {
      std::vector<T> sum(in_row);
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / oh, i = r % oh;
        const T* r0 = x + (b * h + i) * in_row;
        const T* r1 = r0 + in_row;
        const T* r2 = r1 + in_row;
        for (int64_t k = 0; k < in_row; ++k) sum[k] = (r0[k] + r1[k]) + r2[k];
        T* out = y + r * out_row;
        for (int64_t k = 0; k < out_row; ++k) {
          out[k] = ((sum[k] + sum[k + c]) + sum[k + 2 * c]) * ninth;
        }
      }
    });
  }
};

template <typename T>
class BoxFilter3x3GradOp : public OpKernel {
 public:
  explicit BoxFilter3x3GradOp(OpKernelConstruction* context) : OpKernel(context) {}

  void Compute(OpKernelContext* context) override {
    const Tensor& grad = context->input(0);
    OP_REQUIRES(context, grad.dims() == 4,
                ::tensorflow::errors::InvalidArgument(
                    "BoxFilter3x3Grad: dy must be [B, H - 2, W - 2, C], got shape ",
                    grad.shape().DebugString()));
    const int64_t batch = grad.dim_size(0), oh = grad.dim_size(1), ow = grad.dim_size(2),
                  c = grad.dim_size(3);
    const int64_t h = oh + 2, w = ow + 2;
    Tensor* output = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, TensorShape({batch, h, w, c}), &output));
    if (output->NumElements() == 0) return;
    const T* dy = grad.flat<T>().data();
    T* dx = output->flat<T>().data();
    const int64_t in_row = w * c, out_row = ow * c;
    const T ninth = T(1) / T(9);
    ShardRows(context, batch * h, in_row, [&](int64_t begin, int64_t end) {
      // sum[k]: the column of dy rows i - 2 .. i (those that exist) at position k, with c zeros
      // of padding on both sides, so the horizontal 3-sum needs no bounds.
      std::vector<T> sum(out_row + 4 * c, T(0));
      T* s = sum.data() + 2 * c;
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / h, i = r % h;
        const int64_t first = std::max<int64_t>(0, i - 2), last = std::min<int64_t>(oh - 1, i);
        const T* base = dy + b * oh * out_row;
        if (first > last) {
          std::fill(s, s + out_row, T(0));
        } else {
          const T* g0 = base + first * out_row;
          std::copy(g0, g0 + out_row, s);
          for (int64_t row = first + 1; row <= last; ++row) {
            const T* g = base + row * out_row;
            for (int64_t k = 0; k < out_row; ++k) s[k] += g[k];
          }
        }
        T* out = dx + r * in_row;
        for (int64_t k = 0; k < in_row; ++k) {
          out[k] = ((s[k - 2 * c] + s[k - c]) + s[k]) * ninth;
        }
      }
    });
  }
};

// The input's shape with H and W 2 smaller (the filter, VALID) or 2 larger (its gradient).
absl::Status SpatialShape(InferenceContext* ctx, bool grow) {
  ShapeHandle in;
  TF_RETURN_IF_ERROR(ctx->WithRank(ctx->input(0), 4, &in));
  DimensionHandle h, w;
  if (grow) {
    TF_RETURN_IF_ERROR(ctx->Add(ctx->Dim(in, 1), 2, &h));
    TF_RETURN_IF_ERROR(ctx->Add(ctx->Dim(in, 2), 2, &w));
  } else {
    TF_RETURN_IF_ERROR(ctx->Subtract(ctx->Dim(in, 1), 2, &h));
    TF_RETURN_IF_ERROR(ctx->Subtract(ctx->Dim(in, 2), 2, &w));
  }
  ctx->set_output(0, ctx->MakeShape({ctx->Dim(in, 0), h, w, ctx->Dim(in, 3)}));
  return absl::OkStatus();
}

}  // namespace

REGISTER_OP("BoxFilter3x3")
    .Attr("T: {float, double}")
    .Input("x: T")
    .Output("y: T")
    .SetShapeFn([](InferenceContext* ctx) { return SpatialShape(ctx, /*grow=*/false); })
    .Doc(R"doc(
Mean of every 3x3 window of each channel, VALID: slim.avg_pool2d(x, 3, 1, 'VALID').

x: [B, H, W, C], H and W at least 3.
y: [B, H - 2, W - 2, C].
)doc");

REGISTER_OP("BoxFilter3x3Grad")
    .Attr("T: {float, double}")
    .Input("dy: T")
    .Output("dx: T")
    .SetShapeFn([](InferenceContext* ctx) { return SpatialShape(ctx, /*grow=*/true); })
    .Doc(R"doc(
The gradient of BoxFilter3x3 with respect to x, given the gradient dy of its output.

dy: [B, H - 2, W - 2, C].
dx: [B, H, W, C].
)doc");

REGISTER_KERNEL_BUILDER(Name("BoxFilter3x3").Device(DEVICE_CPU).TypeConstraint<float>("T"),
                        BoxFilter3x3Op<float>);
REGISTER_KERNEL_BUILDER(Name("BoxFilter3x3").Device(DEVICE_CPU).TypeConstraint<double>("T"),
                        BoxFilter3x3Op<double>);
REGISTER_KERNEL_BUILDER(Name("BoxFilter3x3Grad").Device(DEVICE_CPU).TypeConstraint<float>("T"),
                        BoxFilter3x3GradOp<float>);
REGISTER_KERNEL_BUILDER(Name("BoxFilter3x3Grad").Device(DEVICE_CPU).TypeConstraint<double>("T"),
                        BoxFilter3x3GradOp<double>);

}  // namespace vid2depth_indoor
