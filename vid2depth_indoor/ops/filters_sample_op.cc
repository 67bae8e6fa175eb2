// vid2depth's bilinear sampler with its validity mask (geometry/sampling.py:
// bilinear_sample_xy), and its gradient, as two CPU ops of the `filters` library
// (vid2depth_indoor/ops/filters.py: bilinear_sample). The stock-op version takes about 50 graph
// ops per warp and its gradient about as many again (16 warps per paper-mode train step: a
// quarter of the step's graph, and of the time to trace it); these take one op each way.
//
// For every output pixel, with x0 = int32(floor(x)) (NaN, +-inf and |x| >= 2^31 give INT_MIN,
// as TensorFlow's float -> int32 cast does on x86), x1 = x0 + 1, the same for y:
//   mask   = 'original': x0 >= 0, x1 <= W-1, y0 >= 0, y1 <= H-1;
//            'inclusive': 0 <= x <= W-1 and 0 <= y <= H-1;
//   x0c = clamp(x0, 0, W-1), y0c likewise; xn = min(x0c + 1, W-1), yn = min(y0c + 1, H-1);
//   dx = x0 < 0 ? 1 : clamp(x1, 0, W-1) - x, dy likewise;
//   out[c] = dx dy I(x0c, y0c) + dx (1 - dy) I(x0c, yn) + (1 - dx) dy I(xn, y0c)
//            + (1 - dx)(1 - dy) I(xn, yn)      (summed in this order).
// The gradient: each of the four image pixels gets its weight times the output gradient
// (summed over every output pixel that reads it); x gets -sum_c g_c (dy (I00 - I10) +
// (1 - dy)(I01 - I11)) where x0 >= 0 (else 0: dx is the constant 1 there), y likewise; the mask
// has none. These are the gradients TensorFlow derives for the stock-op version.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <limits>
#include <string>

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

// Work per output pixel and channel, for the sharder's unit sizes.
constexpr int64_t kCostPerSample = 12;

template <typename T>
inline int32_t FloorToInt32(T v) {
  const T f = std::floor(v);
  if (!(f >= T(-2147483648.0) && f < T(2147483648.0))) {
    return std::numeric_limits<int32_t>::min();
  }
  return static_cast<int32_t>(f);
}

inline int32_t Clamp(int32_t v, int32_t lo, int32_t hi) { return std::min(std::max(v, lo), hi); }

// Where one output pixel reads: four pixel offsets into its batch item's image and their
// weights, dx and dy, whether x and y carry a gradient, and the mask.
template <typename T>
struct Corners {
  int64_t i00, i01, i10, i11;
  T w00, w01, w10, w11;
  T dx, dy, one_minus_dx, one_minus_dy;
  bool x_free, y_free;
  bool valid;
};

template <typename T>
inline Corners<T> Locate(T x, T y, int32_t width, int32_t height, bool inclusive) {
  const int32_t x0 = FloorToInt32(x), y0 = FloorToInt32(y);
  // + 1 with int32 wrap-around, as the stock version's int32 add.
  const int32_t x1 = static_cast<int32_t>(static_cast<uint32_t>(x0) + 1u);
  const int32_t y1 = static_cast<int32_t>(static_cast<uint32_t>(y0) + 1u);
  const int32_t max_x = width - 1, max_y = height - 1;
  Corners<T> c;
  if (inclusive) {
    c.valid = x >= T(0) && x <= T(max_x) && y >= T(0) && y <= T(max_y);
  } else {
    c.valid = x0 >= 0 && x1 <= max_x && y0 >= 0 && y1 <= max_y;
  }
  c.x_free = x0 >= 0;
  c.y_free = y0 >= 0;
  c.dx = c.x_free ? T(Clamp(x1, 0, max_x)) - x : T(1);
  c.dy = c.y_free ? T(Clamp(y1, 0, max_y)) - y : T(1);
  c.one_minus_dx = T(1) - c.dx;
  c.one_minus_dy = T(1) - c.dy;
  c.w00 = c.dx * c.dy;
  c.w01 = c.dx * c.one_minus_dy;
  c.w10 = c.one_minus_dx * c.dy;
  c.w11 = c.one_minus_dx * c.one_minus_dy;
  const int32_t x0c = Clamp(x0, 0, max_x), y0c = Clamp(y0, 0, max_y);
  const int32_t xn = std::min(x0c + 1, max_x), yn = std::min(y0c + 1, max_y);
  c.i00 = int64_t{y0c} * width + x0c;
  c.i01 = int64_t{yn} * width + x0c;
  c.i10 = int64_t{y0c} * width + xn;
  c.i11 = int64_t{yn} * width + xn;
  return c;
}

absl::Status ParseRule(OpKernelConstruction* context, bool* inclusive) {
  std::string rule;
  TF_RETURN_IF_ERROR(context->GetAttr("mask_edge_rule", &rule));
  if (rule != "original" && rule != "inclusive") {
    return ::tensorflow::errors::InvalidArgument(
        "BilinearSample: mask_edge_rule must be 'original' or 'inclusive', got '", rule, "'");
  }
  *inclusive = rule == "inclusive";
  return absl::OkStatus();
}

// Checks image [B, H, W, C] (H, W >= 1) and x, y [B, h, w] of one shape.
absl::Status CheckInputs(const char* op, const Tensor& image, const Tensor& x, const Tensor& y) {
  if (image.dims() != 4 || image.dim_size(1) < 1 || image.dim_size(2) < 1) {
    return ::tensorflow::errors::InvalidArgument(op, ": image must be [B, H, W, C], got shape ",
                                                 image.shape().DebugString());
  }
  if (x.dims() != 3 || x.shape() != y.shape() || x.dim_size(0) != image.dim_size(0)) {
    return ::tensorflow::errors::InvalidArgument(
        op, ": x and y must be [B, h, w] with the image's B, got ", x.shape().DebugString(),
        " and ", y.shape().DebugString(), " for image ", image.shape().DebugString());
  }
  if (image.dim_size(1) > std::numeric_limits<int32_t>::max() ||
      image.dim_size(2) > std::numeric_limits<int32_t>::max()) {
    return ::tensorflow::errors::InvalidArgument(op, ": image too large");
  }
  return absl::OkStatus();
}

template <typename T>
class BilinearSampleOp : public OpKernel {
 public:
  explicit BilinearSampleOp(OpKernelConstruction* context) : OpKernel(context) {
    OP_REQUIRES_OK(context, ParseRule(context, &inclusive_));
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& image = context->input(0);
    const Tensor& x_in = context->input(1);
    const Tensor& y_in = context->input(2);
    OP_REQUIRES_OK(context, CheckInputs("BilinearSample", image, x_in, y_in));
    const int64_t batch = image.dim_size(0), height = image.dim_size(1),
                  width = image.dim_size(2), channels = image.dim_size(3);
    const int64_t oh = x_in.dim_size(1), ow = x_in.dim_size(2);
    Tensor* sampled = nullptr;
    Tensor* mask = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(
                                0, TensorShape({batch, oh, ow, channels}), &sampled));
    OP_REQUIRES_OK(context, context->allocate_output(1, TensorShape({batch, oh, ow, 1}), &mask));
    const int64_t per_item = oh * ow;
    if (batch * per_item == 0) return;
    const T* img = image.flat<T>().data();
    const T* xs = x_in.flat<T>().data();
    const T* ys = y_in.flat<T>().data();
    T* out = sampled->flat<T>().data();
    T* valid = mask->flat<T>().data();
    const bool inclusive = inclusive_;
    const auto* threads = context->device()->tensorflow_cpu_worker_threads();
    ::tensorflow::Shard(
        threads->num_threads, threads->workers, batch * per_item,
        kCostPerSample * std::max<int64_t>(channels, 1), [&](int64_t begin, int64_t end) {
          for (int64_t p = begin; p < end; ++p) {
            const int64_t b = p / per_item;
            const Corners<T> c = Locate(xs[p], ys[p], static_cast<int32_t>(width),
                                        static_cast<int32_t>(height), inclusive);
            valid[p] = c.valid ? T(1) : T(0);
            const T* base = img + b * height * width * channels;
            const T* p00 = base + c.i00 * channels;
            const T* p01 = base + c.i01 * channels;
            const T* p10 = base + c.i10 * channels;
            const T* p11 = base + c.i11 * channels;
            T* o = out + p * channels;
            for (int64_t k = 0; k < channels; ++k) {
              o[k] = ((c.w00 * p00[k] + c.w01 * p01[k]) + c.w10 * p10[k]) + c.w11 * p11[k];
            }
          }
        });
  }

 private:
  bool inclusive_ = false;
};

template <typename T>
class BilinearSampleGradOp : public OpKernel {
 public:
  explicit BilinearSampleGradOp(OpKernelConstruction* context) : OpKernel(context) {
    OP_REQUIRES_OK(context, ParseRule(context, &inclusive_));
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& grad = context->input(0);
    const Tensor& image = context->input(1);
    const Tensor& x_in = context->input(2);
    const Tensor& y_in = context->input(3);
    OP_REQUIRES_OK(context, CheckInputs("BilinearSampleGrad", image, x_in, y_in));
    const int64_t batch = image.dim_size(0), height = image.dim_size(1),
                  width = image.dim_size(2), channels = image.dim_size(3);
    const int64_t oh = x_in.dim_size(1), ow = x_in.dim_size(2);
    OP_REQUIRES(context, grad.shape() == TensorShape({batch, oh, ow, channels}),
                ::tensorflow::errors::InvalidArgument(
                    "BilinearSampleGrad: grad must be [B, h, w, C] = ",
                    TensorShape({batch, oh, ow, channels}).DebugString(), ", got ",
                    grad.shape().DebugString()));
    Tensor* d_image = nullptr;
    Tensor* d_x = nullptr;
    Tensor* d_y = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, image.shape(), &d_image));
    OP_REQUIRES_OK(context, context->allocate_output(1, x_in.shape(), &d_x));
    OP_REQUIRES_OK(context, context->allocate_output(2, y_in.shape(), &d_y));
    const int64_t per_item = oh * ow, image_item = height * width * channels;
    T* di = d_image->flat<T>().data();
    std::fill(di, di + batch * image_item, T(0));
    if (batch * per_item == 0) return;
    const T* g = grad.flat<T>().data();
    const T* img = image.flat<T>().data();
    const T* xs = x_in.flat<T>().data();
    const T* ys = y_in.flat<T>().data();
    T* gx = d_x->flat<T>().data();
    T* gy = d_y->flat<T>().data();
    const bool inclusive = inclusive_;
    // One batch item per work unit: its output pixels scatter into its own image gradient, in
    // a fixed order (the result does not depend on the thread count).
    const auto* threads = context->device()->tensorflow_cpu_worker_threads();
    ::tensorflow::Shard(
        threads->num_threads, threads->workers, batch,
        kCostPerSample * 2 * per_item * std::max<int64_t>(channels, 1),
        [&](int64_t begin, int64_t end) {
          for (int64_t b = begin; b < end; ++b) {
            const T* base = img + b * image_item;
            T* dbase = di + b * image_item;
            for (int64_t q = 0; q < per_item; ++q) {
              const int64_t p = b * per_item + q;
              const Corners<T> c = Locate(xs[p], ys[p], static_cast<int32_t>(width),
                                          static_cast<int32_t>(height), inclusive);
              const T* p00 = base + c.i00 * channels;
              const T* p01 = base + c.i01 * channels;
              const T* p10 = base + c.i10 * channels;
              const T* p11 = base + c.i11 * channels;
              T* d00 = dbase + c.i00 * channels;
              T* d01 = dbase + c.i01 * channels;
              T* d10 = dbase + c.i10 * channels;
              T* d11 = dbase + c.i11 * channels;
              const T* gp = g + p * channels;
              T g00 = T(0), g01 = T(0), g10 = T(0), g11 = T(0);  // d loss / d weight
              for (int64_t k = 0; k < channels; ++k) {
                const T gk = gp[k];
                g00 += gk * p00[k];
                g01 += gk * p01[k];
                g10 += gk * p10[k];
                g11 += gk * p11[k];
                d00[k] += c.w00 * gk;
                d01[k] += c.w01 * gk;
                d10[k] += c.w10 * gk;
                d11[k] += c.w11 * gk;
              }
              gx[p] = c.x_free ? -(c.dy * (g00 - g10) + c.one_minus_dy * (g01 - g11)) : T(0);
              gy[p] = c.y_free ? -(c.dx * (g00 - g01) + c.one_minus_dx * (g10 - g11)) : T(0);
            }
          }
        });
  }

 private:
  bool inclusive_ = false;
};

absl::Status SampleShape(InferenceContext* ctx) {
  ShapeHandle image, x, y;
  TF_RETURN_IF_ERROR(ctx->WithRank(ctx->input(0), 4, &image));
  TF_RETURN_IF_ERROR(ctx->WithRank(ctx->input(1), 3, &x));
  TF_RETURN_IF_ERROR(ctx->WithRank(ctx->input(2), 3, &y));
  TF_RETURN_IF_ERROR(ctx->Merge(x, y, &x));
  DimensionHandle b;
  TF_RETURN_IF_ERROR(ctx->Merge(ctx->Dim(image, 0), ctx->Dim(x, 0), &b));
  ctx->set_output(0, ctx->MakeShape({b, ctx->Dim(x, 1), ctx->Dim(x, 2), ctx->Dim(image, 3)}));
  ctx->set_output(1, ctx->MakeShape({b, ctx->Dim(x, 1), ctx->Dim(x, 2), ctx->MakeDim(1)}));
  return absl::OkStatus();
}

}  // namespace

REGISTER_OP("BilinearSample")
    .Attr("T: {float, double}")
    .Attr("mask_edge_rule: {'original', 'inclusive'} = 'original'")
    .Input("image: T")
    .Input("x: T")
    .Input("y: T")
    .Output("sampled: T")
    .Output("mask: T")
    .SetShapeFn(SampleShape)
    .Doc(R"doc(
vid2depth's bilinear sample of image at pixel coordinates (x, y), with its validity mask.

image: [B, H, W, C].
x: [B, h, w], column coordinates (pixel 0 is the centre of the first column).
y: [B, h, w], row coordinates.
sampled: [B, h, w, C].
mask: [B, h, w, 1], 1 where the sample is valid under mask_edge_rule, else 0.
)doc");

REGISTER_OP("BilinearSampleGrad")
    .Attr("T: {float, double}")
    .Attr("mask_edge_rule: {'original', 'inclusive'} = 'original'")
    .Input("grad: T")
    .Input("image: T")
    .Input("x: T")
    .Input("y: T")
    .Output("d_image: T")
    .Output("d_x: T")
    .Output("d_y: T")
    .SetShapeFn([](InferenceContext* ctx) {
      ctx->set_output(0, ctx->input(1));
      ctx->set_output(1, ctx->input(2));
      ctx->set_output(2, ctx->input(3));
      return absl::OkStatus();
    })
    .Doc(R"doc(
The gradients of BilinearSample's sampled output with respect to image, x and y.

grad: [B, h, w, C], the gradient of sampled.
)doc");

REGISTER_KERNEL_BUILDER(Name("BilinearSample").Device(DEVICE_CPU).TypeConstraint<float>("T"),
                        BilinearSampleOp<float>);
REGISTER_KERNEL_BUILDER(Name("BilinearSample").Device(DEVICE_CPU).TypeConstraint<double>("T"),
                        BilinearSampleOp<double>);
REGISTER_KERNEL_BUILDER(
    Name("BilinearSampleGrad").Device(DEVICE_CPU).TypeConstraint<float>("T"),
    BilinearSampleGradOp<float>);
REGISTER_KERNEL_BUILDER(
    Name("BilinearSampleGrad").Device(DEVICE_CPU).TypeConstraint<double>("T"),
    BilinearSampleGradOp<double>);

}  // namespace vid2depth_indoor
