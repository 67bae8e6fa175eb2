// MedianFilter2D: an exact, fast 2-D median filter with scipy.ndimage's boundary rules.
//
// y = MedianFilter2D(x, size) for x float32 [B, H, W, C] equals, per batch item and channel,
// scipy.ndimage.median_filter(x[b, :, :, c], size=size, mode='reflect'):
//   * window: size x size; output pixel (y, x) covers input rows y - size/2 to
//     y - size/2 + size - 1 (and the same for columns): scipy's placement, even sizes included;
//   * boundary: 'reflect' (d c b a | a b c d | d c b a; TensorFlow's SYMMETRIC padding),
//     repeated with period 2n when the window is larger than the image;
//   * value: the element of rank size*size/2 (0-based) of the sorted window, i.e. the upper of
//     the two middle elements for an even count, as scipy's rank filter; always an input value.
//   * NaN: ordered above +inf (numpy.sort's order), so an output is NaN iff at least
//     size*size - size*size/2 elements of its window are NaN; -0.0 sorts just below +0.0.
//
// Algorithm: the output is cut into tiles of about 2 size x 2 size pixels (at least 48 x 48). For
// a tile, every element of the reflect-padded region its windows cover gets its rank in a sort
// of that region (LSD radix sort of order-preserving 32-bit keys), so each element has a
// distinct rank. The window is then a presence map over those ranks, slid in a boustrophedon
// path over the tile: each step clears `size` ranks and sets `size` others, keeps the count of
// window elements below the current median rank, and moves the median to its new rank by
// popcount-scanning the few 64-rank chunks between (a Huang-style update, exact because the
// ranks are). Tiles of every image and channel run in parallel on TensorFlow's CPU thread pool.
// No gradient is registered (vid2depth_indoor/ops/filters.py declares none).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__BMI2__) || defined(__AVX2__) || defined(__AVX512BW__)
#include <immintrin.h>
#endif

#include "tensorflow/core/framework/op.h"
#include "tensorflow/core/framework/op_kernel.h"
#include "tensorflow/core/framework/shape_inference.h"
#include "tensorflow/core/framework/tensor.h"
#include "tensorflow/core/platform/threadpool.h"
#include "vid2depth_indoor/ops/version_stamp.h"

VID2DEPTH_TF_VERSION_STAMP(filters)

namespace vid2depth_indoor {
namespace {

using ::tensorflow::OpKernel;
using ::tensorflow::OpKernelConstruction;
using ::tensorflow::OpKernelContext;
using ::tensorflow::Tensor;
using ::tensorflow::shape_inference::InferenceContext;
using ::tensorflow::shape_inference::ShapeHandle;

// scipy.ndimage mode='reflect' index map, periodic with period 2n for any offset.
inline int64_t ReflectIndex(int64_t i, int64_t n) {
  const int64_t period = 2 * n;
  int64_t m = i % period;
  if (m < 0) m += period;
  return m < n ? m : period - 1 - m;
}

// Monotone map float -> uint32 (a < b as floats iff key(a) < key(b)); all NaNs map to the top.
inline uint32_t SortKey(float v) {
  if (std::isnan(v)) return 0xFFFFFFFFu;
  uint32_t u;
  std::memcpy(&u, &v, sizeof(u));
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

inline float KeyValue(uint32_t key) {
  const uint32_t u = (key & 0x80000000u) ? (key ^ 0x80000000u) : ~key;
  float v;
  std::memcpy(&v, &u, sizeof(v));
  return v;
}

// Position of the j-th (0-based) set bit of m; m has more than j set bits.
inline int SelectBit(uint64_t m, int j) {
#if defined(__BMI2__)
  return static_cast<int>(_tzcnt_u64(_pdep_u64(uint64_t{1} << j, m)));
#else
  for (int i = 0; i < j; ++i) m &= m - 1;
  return __builtin_ctzll(m);
#endif
}

// A tile of output pixels with its window region ranked: the region of the reflect-padded image
// that the tile's windows cover, (tile_h + size - 1) x (tile_w + size - 1) elements, each with
// its distinct rank in a sort of the region. Local (per-tile) ranks keep the window dense in
// rank space (a tenth of the region or more for tiles of 2 size x 2 size), so the median moves
// by only a few 64-rank chunks per step; ranks over a whole image would spread a window so
// thinly that each move would scan tens to hundreds of chunks.
struct RankedTile {
  int64_t rows = 0;  // region rows: tile_h + size - 1
  int64_t cols = 0;  // region columns: tile_w + size - 1
  // rank_t[px * rows + py]: rank of region element (py, px); column-major so the horizontal
  // window steps, which dominate, read `size` consecutive ranks.
  std::vector<uint32_t> rank_t;
  // sorted[r]: the value of rank r.
  std::vector<float> sorted;
  // Radix sort buffers, reused from tile to tile by the same worker.
  std::vector<uint64_t> keys, scratch;
};

// Ranks the region of output tile rows [y0, y0 + tile_h) x cols [x0, x0 + tile_w) of one
// image (x points at its first element; row_step and col_step are its strides).
void RankTile(const float* image, int64_t row_step, int64_t col_step, int64_t size, int64_t y0,
              int64_t x0, int64_t tile_h, int64_t tile_w, const std::vector<int64_t>& row_map,
              const std::vector<int64_t>& col_map, RankedTile* tile) {
  const int64_t rows = tile_h + size - 1, cols = tile_w + size - 1, n = rows * cols;
  tile->rows = rows;
  tile->cols = cols;
  std::vector<uint64_t>& a = tile->keys;
  std::vector<uint64_t>& tmp = tile->scratch;
  a.resize(n);
  tmp.resize(n);
  // (key << 32 | index): one 64-bit move carries both through the radix passes.
  for (int64_t px = 0; px < cols; ++px) {
    const float* column = image + col_map[x0 + px] * col_step;
    uint64_t* dst = a.data() + px * rows;
    const uint64_t base = static_cast<uint64_t>(px * rows);
    for (int64_t py = 0; py < rows; ++py) {
      const float v = column[row_map[y0 + py] * row_step];
      dst[py] = (static_cast<uint64_t>(SortKey(v)) << 32) | (base + py);
    }
  }
  // LSD radix sort of the 32 key bits, four 8-bit digits counted in one pass; a digit that
  // every element shares (common: nearby depths share their exponent bits) is skipped.
  int64_t count[4][256] = {};
  for (int64_t i = 0; i < n; ++i) {
    const uint64_t e = a[i];
    ++count[0][(e >> 32) & 0xFF];
    ++count[1][(e >> 40) & 0xFF];
    ++count[2][(e >> 48) & 0xFF];
    ++count[3][(e >> 56) & 0xFF];
  }
  for (int pass = 0; pass < 4; ++pass) {
    const int shift = 32 + 8 * pass;
    int64_t* c = count[pass];
    if (c[(a[0] >> shift) & 0xFF] == n) continue;
    int64_t sum = 0;
    for (int d = 0; d < 256; ++d) {
      const int64_t k = c[d];
      c[d] = sum;
      sum += k;
    }
    for (int64_t i = 0; i < n; ++i) tmp[c[(a[i] >> shift) & 0xFF]++] = a[i];
    a.swap(tmp);
  }
  tile->rank_t.resize(n);
  tile->sorted.resize(n);
  for (int64_t r = 0; r < n; ++r) {
    const uint64_t e = a[r];
    tile->rank_t[e & 0xFFFFFFFFu] = static_cast<uint32_t>(r);
    tile->sorted[r] = KeyValue(static_cast<uint32_t>(e >> 32));
  }
}

// A window of distinct ranks, stored as one presence byte per rank (0xFF in the window, 0
// not), with the rank of its k-th smallest element. Bytes rather than bits: an insertion or
// erasure is then a plain store instead of a read-modify-write of a shared word (the sliding
// loop's bottleneck), while a scan still covers 64 ranks per step (one 64-byte chunk -> one
// 64-bit mask).
class RankWindow {
 public:
  RankWindow(int64_t num_ranks, int64_t k)
      : present_(((num_ranks + 63) / 64) * 64, 0), k_(k) {}

  // Adds a rank that is not in the window.
  inline void Insert(uint32_t r) {
    present_[r] = 0xFF;
    below_ += (r < median_);
  }
  // Removes a rank that is in the window.
  inline void Erase(uint32_t r) {
    present_[r] = 0;
    below_ -= (r < median_);
  }
  // Erases n ranks and inserts n others. The count below the median is a separate loop that
  // the compiler vectorises, leaving the stores free of its dependency chain.
  inline void Replace(const uint32_t* leaving, const uint32_t* entering, int64_t n) {
    const uint32_t median = median_;
    int64_t delta = 0;
    for (int64_t i = 0; i < n; ++i) {
      delta += static_cast<int64_t>(entering[i] < median) -
               static_cast<int64_t>(leaving[i] < median);
    }
    uint8_t* present = present_.data();
    for (int64_t i = 0; i < n; ++i) present[leaving[i]] = 0;
    for (int64_t i = 0; i < n; ++i) present[entering[i]] = 0xFF;
    below_ += delta;
  }

  // Moves median_ to the window's k-th (0-based) smallest rank. below_ counts the window's
  // ranks under median_ (which itself may have left), so the target is the (k - below_)-th
  // present rank from median_ upwards, or the (below_ - k)-th one below it; with at most
  // `size` insertions and erasures per step, that is a few chunks away.
  inline uint32_t Median() {
    int64_t w = median_ >> 6;
    if (below_ <= k_) {
      int64_t j = k_ - below_;
      uint64_t m = Chunk(w) & (~uint64_t{0} << (median_ & 63));
      int64_t c = __builtin_popcountll(m);
      while (c <= j) {
        j -= c;
        m = Chunk(++w);
        c = __builtin_popcountll(m);
      }
      median_ = static_cast<uint32_t>((w << 6) + SelectBit(m, static_cast<int>(j)));
    } else {
      int64_t j = below_ - k_;
      uint64_t m = Chunk(w) & ((uint64_t{1} << (median_ & 63)) - 1);
      int64_t c = __builtin_popcountll(m);
      while (c < j) {
        j -= c;
        m = Chunk(--w);
        c = __builtin_popcountll(m);
      }
      median_ = static_cast<uint32_t>((w << 6) + SelectBit(m, static_cast<int>(c - j)));
    }
    below_ = k_;
    return median_;
  }

 private:
  // Bit i of the result: rank 64 * w + i is in the window.
  inline uint64_t Chunk(int64_t w) const {
    const uint8_t* p = present_.data() + (w << 6);
#if defined(__AVX512BW__)
    const __m512i v = _mm512_loadu_si512(reinterpret_cast<const void*>(p));
    return _mm512_movepi8_mask(v);
#elif defined(__AVX2__)
    const __m256i lo = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p));
    const __m256i hi = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p + 32));
    return static_cast<uint32_t>(_mm256_movemask_epi8(lo)) |
           (static_cast<uint64_t>(static_cast<uint32_t>(_mm256_movemask_epi8(hi))) << 32);
#else
    uint64_t m = 0;
    for (int i = 0; i < 64; ++i) m |= static_cast<uint64_t>(p[i] >> 7) << i;
    return m;
#endif
  }

  std::vector<uint8_t> present_;
  int64_t k_;
  uint32_t median_ = 0;
  int64_t below_ = 0;
};

// Filters one ranked tile of tile_h x tile_w outputs into out (its top-left output; row_step
// and col_step are the output strides), sliding the window in a boustrophedon path.
void FilterTile(const RankedTile& tile, int64_t size, int64_t tile_h, int64_t tile_w, float* out,
                int64_t row_step, int64_t col_step) {
  const uint32_t* rt = tile.rank_t.data();
  const float* sorted = tile.sorted.data();
  const int64_t rows = tile.rows;
  RankWindow window(rows * tile.cols, size * size / 2);
  for (int64_t dx = 0; dx < size; ++dx) {
    const uint32_t* column = rt + dx * rows;
    for (int64_t dy = 0; dy < size; ++dy) window.Insert(column[dy]);
  }
  int64_t x = 0;
  bool rightwards = true;
  for (int64_t y = 0; y < tile_h; ++y) {
    if (y > 0) {
      // Down one row: region row y - 1 leaves, region row y + size - 1 enters.
      for (int64_t dx = 0; dx < size; ++dx) {
        const uint32_t* column = rt + (x + dx) * rows;
        window.Erase(column[y - 1]);
        window.Insert(column[y + size - 1]);
      }
    }
    float* out_row = out + y * row_step;
    out_row[x * col_step] = sorted[window.Median()];
    for (int64_t step = 1; step < tile_w; ++step) {
      const uint32_t* leaving;
      const uint32_t* entering;
      if (rightwards) {
        leaving = rt + x * rows + y;
        entering = rt + (x + size) * rows + y;
        ++x;
      } else {
        leaving = rt + (x + size - 1) * rows + y;
        entering = rt + (x - 1) * rows + y;
        --x;
      }
      window.Replace(leaving, entering, size);
      out_row[x * col_step] = sorted[window.Median()];
    }
    rightwards = !rightwards;
  }
}

// Splits n outputs into equal tiles of about `target` (at least 1 tile).
inline int64_t NumTiles(int64_t n, int64_t target) {
  return std::max<int64_t>(1, (n + target - 1) / target);
}

class MedianFilter2DOp : public OpKernel {
 public:
  explicit MedianFilter2DOp(OpKernelConstruction* context) : OpKernel(context) {
    OP_REQUIRES_OK(context, context->GetAttr("size", &size_));
    OP_REQUIRES(context, size_ >= 1,
                ::tensorflow::errors::InvalidArgument("MedianFilter2D: size=", size_,
                                                      " must be >= 1"));
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& input = context->input(0);
    OP_REQUIRES(context, input.dims() == 4,
                ::tensorflow::errors::InvalidArgument(
                    "MedianFilter2D: x must be float32 [B, H, W, C], got shape ",
                    input.shape().DebugString()));
    Tensor* output = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, input.shape(), &output));
    const int64_t batch = input.dim_size(0), h = input.dim_size(1), w = input.dim_size(2),
                  channels = input.dim_size(3);
    if (input.NumElements() == 0) return;
    const float* x = input.flat<float>().data();
    float* y = output->flat<float>().data();
    if (size_ == 1) {
      std::memcpy(y, x, sizeof(float) * input.NumElements());
      return;
    }
    const int64_t size = size_;
    const int64_t lo = size / 2;
    const int64_t hp = h + size - 1, wp = w + size - 1;
    // Tiles hold (tile + size - 1)^2 ranked elements with 32-bit indices.
    OP_REQUIRES(context, size <= 4096,
                ::tensorflow::errors::InvalidArgument("MedianFilter2D: size=", size,
                                                      " is too large (at most 4096)"));
    std::vector<int64_t> row_map(hp), col_map(wp);
    for (int64_t i = 0; i < hp; ++i) row_map[i] = ReflectIndex(i - lo, h);
    for (int64_t i = 0; i < wp; ++i) col_map[i] = ReflectIndex(i - lo, w);

    // Tiles of about 2 size x 2 size outputs, at least 48 x 48: a tile costs a sort of its
    // (tile + size - 1)^2 region plus one window initialisation, so larger tiles sort less per
    // output, while smaller ones keep the window dense in rank space (see RankedTile); this
    // balance was the fastest for sizes 3 to 55 at 192 x 320.
    const int64_t target = std::max<int64_t>(2 * size, 48);
    const int64_t tiles_y = NumTiles(h, target), tiles_x = NumTiles(w, target);
    const int64_t tiles = tiles_y * tiles_x;
    const int64_t row_step = w * channels, col_step = channels;
    auto* pool = context->device()->tensorflow_cpu_worker_threads()->workers;
    // One set of tile buffers per worker id (ids run 0 .. NumThreads() inclusive), reused from
    // tile to tile instead of reallocated.
    std::vector<RankedTile> buffers(pool->NumThreads() + 1);
    pool->ParallelForWithWorkerId(
        batch * channels * tiles, ::tensorflow::thread::ThreadPool::SchedulingParams::Fixed(1),
        [&](int64_t begin, int64_t end, int worker) {
          RankedTile& tile = buffers[worker];
          for (int64_t unit = begin; unit < end; ++unit) {
            const int64_t image = unit / tiles, t = unit % tiles;
            const int64_t b = image / channels, c = image % channels;
            const int64_t ty = t / tiles_x, tx = t % tiles_x;
            const int64_t y0 = h * ty / tiles_y, y1 = h * (ty + 1) / tiles_y;
            const int64_t x0 = w * tx / tiles_x, x1 = w * (tx + 1) / tiles_x;
            if (y0 >= y1 || x0 >= x1) continue;
            const int64_t offset = b * h * w * channels + c;
            RankTile(x + offset, row_step, col_step, size, y0, x0, y1 - y0, x1 - x0, row_map,
                     col_map, &tile);
            FilterTile(tile, size, y1 - y0, x1 - x0, y + offset + y0 * row_step + x0 * col_step,
                       row_step, col_step);
          }
        });
  }

 private:
  int size_ = 1;
};

}  // namespace

REGISTER_OP("MedianFilter2D")
    .Input("x: float")
    .Output("y: float")
    .Attr("size: int >= 1")
    .SetShapeFn([](InferenceContext* c) {
      ShapeHandle shape;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 4, &shape));
      c->set_output(0, shape);
      return absl::OkStatus();
    })
    .Doc(R"doc(
Exact median filter of each channel of x over size x size windows, equal to
scipy.ndimage.median_filter(mode='reflect') per channel (rank size*size/2 of the window; NaN
sorts above +inf). For inference: no gradient.

x: float32 [B, H, W, C].
y: float32 [B, H, W, C].
size: window side in pixels.
)doc");

REGISTER_KERNEL_BUILDER(Name("MedianFilter2D").Device(::tensorflow::DEVICE_CPU),
                        MedianFilter2DOp);

}  // namespace vid2depth_indoor
