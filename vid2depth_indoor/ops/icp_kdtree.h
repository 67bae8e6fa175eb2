// Exact nearest-neighbour search in 3-D for the ICP op: a static kd-tree over the target cloud.
//
// ICP asks the same fixed target cloud q for the nearest neighbour of every source point, ten
// times over, while the source creeps towards it; so the tree is built once per op call and a
// query can start from a hint (the previous iteration's match). A hinted query starts at the
// hint's leaf and climbs towards the root, searching each sibling subtree that may hold a
// closer point, and stops as soon as the ball around the query through the best point found
// lies inside the current node's cell: no point outside that cell can then be closer. With a
// good hint most queries end after a leaf or two instead of descending from the root.
//
// Layout, chosen for the cache: nodes in depth-first order (the left child follows its parent),
// and the points in structure-of-arrays form, leaf by leaf, in the same order, each leaf padded
// to kLeafSlots slots with +inf so that a leaf scan is one fixed-length SIMD loop. Neighbouring
// regions of space lie close together in memory, and the organised (row-major) source clouds of
// vid2depth ask about neighbouring regions one after another.
//
// Only finite target points enter the tree (PCL's KdTreeFLANN on a cloud with is_dense = false
// does the same). The search is exact: a subtree is skipped only when its bounding box is
// farther than the best point found, and the climb stops only when the ball is strictly inside
// a cell, each test with a few ulps of slack so that rounding never hides a closer point. Ties
// between exactly equidistant points go to whichever the search meets first.
#ifndef VID2DEPTH_INDOOR_OPS_ICP_KDTREE_H_
#define VID2DEPTH_INDOOR_OPS_ICP_KDTREE_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#if defined(__SSE2__) || defined(__AVX__) || defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace vid2depth_icp {

// Points per leaf, padding included (a leaf holds more than half of them): two AVX-512 registers
// of floats, four of doubles. Measured against 16: fewer leaves and climbs per query, faster.
constexpr int kLeafSlots = 32;

namespace internal {

// Scans one leaf: if a slot is closer than *best, sets *best and *pos (first + slot index).
template <typename T>
inline void ScanLeafPortable(const T* xs, const T* ys, const T* zs, T qx, T qy, T qz,
                             int32_t first, T* best, int32_t* pos) {
  T d2[kLeafSlots];
  for (int k = 0; k < kLeafSlots; ++k) {
    const T dx = xs[k] - qx, dy = ys[k] - qy, dz = zs[k] - qz;
    d2[k] = dx * dx + dy * dy + dz * dz;
  }
  bool closer = false;
  for (int k = 0; k < kLeafSlots; ++k) closer |= d2[k] < *best;
  if (!closer) return;
  for (int k = 0; k < kLeafSlots; ++k) {
    if (d2[k] < *best) {
      *best = d2[k];
      *pos = first + k;
    }
  }
}

template <typename T>
inline void ScanLeaf(const T* xs, const T* ys, const T* zs, T qx, T qy, T qz, int32_t first,
                     T* best, int32_t* pos) {
  ScanLeafPortable(xs, ys, zs, qx, qy, qz, first, best, pos);
}

#if defined(__AVX512F__)
// Whole registers per leaf: most leaves met while searching hold nothing closer, and the
// compare masks say so without a horizontal reduction.
template <>
inline void ScanLeaf<float>(const float* xs, const float* ys, const float* zs, float qx,
                            float qy, float qz, int32_t first, float* best, int32_t* pos) {
  static_assert(kLeafSlots % 16 == 0, "whole AVX-512 registers per leaf");
  constexpr int kRegisters = kLeafSlots / 16;
  __m512 d2[kRegisters];
  const __m512 bound = _mm512_set1_ps(*best);
  unsigned closer = 0;
  for (int h = 0; h < kRegisters; ++h) {
    const __m512 dx = _mm512_sub_ps(_mm512_loadu_ps(xs + 16 * h), _mm512_set1_ps(qx));
    const __m512 dy = _mm512_sub_ps(_mm512_loadu_ps(ys + 16 * h), _mm512_set1_ps(qy));
    const __m512 dz = _mm512_sub_ps(_mm512_loadu_ps(zs + 16 * h), _mm512_set1_ps(qz));
    d2[h] = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
                          _mm512_mul_ps(dz, dz));
    closer |= _mm512_cmp_ps_mask(d2[h], bound, _CMP_LT_OQ);
  }
  if (closer == 0) return;
  __m512 smallest = d2[0];
  for (int h = 1; h < kRegisters; ++h) smallest = _mm512_min_ps(smallest, d2[h]);
  const float value = _mm512_reduce_min_ps(smallest);
  const __m512 at = _mm512_set1_ps(value);
  for (int h = 0; h < kRegisters; ++h) {
    const unsigned mask = _mm512_cmp_ps_mask(d2[h], at, _CMP_EQ_OQ);
    if (mask != 0) {
      *best = value;
      *pos = first + 16 * h + __builtin_ctz(mask);
      return;
    }
  }
}

template <>
inline void ScanLeaf<double>(const double* xs, const double* ys, const double* zs, double qx,
                             double qy, double qz, int32_t first, double* best, int32_t* pos) {
  constexpr int kRegisters = kLeafSlots / 8;
  __m512d d2[kRegisters];
  const __m512d bound = _mm512_set1_pd(*best);
  unsigned closer = 0;
  for (int h = 0; h < kRegisters; ++h) {
    const __m512d dx = _mm512_sub_pd(_mm512_loadu_pd(xs + 8 * h), _mm512_set1_pd(qx));
    const __m512d dy = _mm512_sub_pd(_mm512_loadu_pd(ys + 8 * h), _mm512_set1_pd(qy));
    const __m512d dz = _mm512_sub_pd(_mm512_loadu_pd(zs + 8 * h), _mm512_set1_pd(qz));
    d2[h] = _mm512_add_pd(_mm512_add_pd(_mm512_mul_pd(dx, dx), _mm512_mul_pd(dy, dy)),
                          _mm512_mul_pd(dz, dz));
    closer |= _mm512_cmp_pd_mask(d2[h], bound, _CMP_LT_OQ);
  }
  if (closer == 0) return;
  __m512d smallest = d2[0];
  for (int h = 1; h < kRegisters; ++h) smallest = _mm512_min_pd(smallest, d2[h]);
  const double value = _mm512_reduce_min_pd(smallest);
  const __m512d at = _mm512_set1_pd(value);
  for (int h = 0; h < kRegisters; ++h) {
    const unsigned mask = _mm512_cmp_pd_mask(d2[h], at, _CMP_EQ_OQ);
    if (mask != 0) {
      *best = value;
      *pos = first + 8 * h + __builtin_ctz(mask);
      return;
    }
  }
}
#elif defined(__AVX2__)
template <>
inline void ScanLeaf<float>(const float* xs, const float* ys, const float* zs, float qx,
                            float qy, float qz, int32_t first, float* best, int32_t* pos) {
  static_assert(kLeafSlots % 8 == 0, "whole AVX registers per leaf");
  alignas(32) float d2[kLeafSlots];
  const __m256 bound = _mm256_set1_ps(*best);
  int closer = 0;
  for (int h = 0; h < kLeafSlots / 8; ++h) {
    const __m256 dx = _mm256_sub_ps(_mm256_loadu_ps(xs + 8 * h), _mm256_set1_ps(qx));
    const __m256 dy = _mm256_sub_ps(_mm256_loadu_ps(ys + 8 * h), _mm256_set1_ps(qy));
    const __m256 dz = _mm256_sub_ps(_mm256_loadu_ps(zs + 8 * h), _mm256_set1_ps(qz));
    const __m256 d = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
                                   _mm256_mul_ps(dz, dz));
    _mm256_store_ps(d2 + 8 * h, d);
    closer |= _mm256_movemask_ps(_mm256_cmp_ps(d, bound, _CMP_LT_OQ));
  }
  if (closer == 0) return;
  for (int k = 0; k < kLeafSlots; ++k) {
    if (d2[k] < *best) {
      *best = d2[k];
      *pos = first + k;
    }
  }
}
#endif

// An axis-aligned box in 4 lanes (x, y, z and a padding lane that is always [-inf, +inf] with
// the query's padding coordinate 0), so that one 4-wide SIMD operation tests all three axes.
template <typename T>
struct alignas(4 * sizeof(T)) Box {
  T lo[4];
  T hi[4];
};

// Squared distance from q (4 lanes, q[3] = 0) to the box; 0 inside.
template <typename T>
inline T BoxGap2(const Box<T>& box, const T* q) {
  T sum = 0;
  for (int d = 0; d < 3; ++d) {
    const T gap = std::max(std::max(box.lo[d] - q[d], q[d] - box.hi[d]), T(0));
    sum += gap * gap;
  }
  return sum;
}

// Distance from q to the nearest face of the box (negative outside).
template <typename T>
inline T BoxRoom(const Box<T>& box, const T* q) {
  T room = std::numeric_limits<T>::infinity();
  for (int d = 0; d < 3; ++d) room = std::min(room, std::min(q[d] - box.lo[d], box.hi[d] - q[d]));
  return room;
}

#if defined(__SSE2__)
template <>
inline float BoxGap2<float>(const Box<float>& box, const float* q) {
  const __m128 qv = _mm_loadu_ps(q);
  const __m128 gap = _mm_max_ps(_mm_max_ps(_mm_sub_ps(_mm_load_ps(box.lo), qv),
                                           _mm_sub_ps(qv, _mm_load_ps(box.hi))),
                                _mm_setzero_ps());
  __m128 sum = _mm_mul_ps(gap, gap);
  sum = _mm_add_ps(sum, _mm_movehl_ps(sum, sum));
  sum = _mm_add_ss(sum, _mm_shuffle_ps(sum, sum, 1));
  return _mm_cvtss_f32(sum);
}

template <>
inline float BoxRoom<float>(const Box<float>& box, const float* q) {
  const __m128 qv = _mm_loadu_ps(q);
  __m128 room = _mm_min_ps(_mm_sub_ps(qv, _mm_load_ps(box.lo)),
                           _mm_sub_ps(_mm_load_ps(box.hi), qv));
  room = _mm_min_ps(room, _mm_movehl_ps(room, room));
  room = _mm_min_ss(room, _mm_shuffle_ps(room, room, 1));
  return _mm_cvtss_f32(room);
}
#endif

#if defined(__AVX__)
template <>
inline double BoxGap2<double>(const Box<double>& box, const double* q) {
  const __m256d qv = _mm256_loadu_pd(q);
  const __m256d gap = _mm256_max_pd(_mm256_max_pd(_mm256_sub_pd(_mm256_load_pd(box.lo), qv),
                                                  _mm256_sub_pd(qv, _mm256_load_pd(box.hi))),
                                    _mm256_setzero_pd());
  const __m256d g2 = _mm256_mul_pd(gap, gap);
  __m128d sum = _mm_add_pd(_mm256_castpd256_pd128(g2), _mm256_extractf128_pd(g2, 1));
  sum = _mm_add_sd(sum, _mm_unpackhi_pd(sum, sum));
  return _mm_cvtsd_f64(sum);
}

template <>
inline double BoxRoom<double>(const Box<double>& box, const double* q) {
  const __m256d qv = _mm256_loadu_pd(q);
  const __m256d room4 = _mm256_min_pd(_mm256_sub_pd(qv, _mm256_load_pd(box.lo)),
                                      _mm256_sub_pd(_mm256_load_pd(box.hi), qv));
  __m128d room = _mm_min_pd(_mm256_castpd256_pd128(room4), _mm256_extractf128_pd(room4, 1));
  room = _mm_min_sd(room, _mm_unpackhi_pd(room, room));
  return _mm_cvtsd_f64(room);
}
#endif

}  // namespace internal

template <typename T>
class KdTree {
 public:
  // Builds the tree over the finite points of `points` (n rows of x, y, z, row-major).
  void Build(const T* points, int64_t n) {
    position_of_.assign(n, -1);
    // Partitioning contiguous records is much faster than partitioning indices into `points`.
    std::vector<Record> records;
    records.reserve(n);
    for (int64_t i = 0; i < n; ++i) {
      const T* pt = points + 3 * i;
      if (std::isfinite(pt[0]) && std::isfinite(pt[1]) && std::isfinite(pt[2])) {
        records.push_back(Record{{pt[0], pt[1], pt[2]}, static_cast<int32_t>(i)});
      }
    }
    size_ = static_cast<int64_t>(records.size());
    // The shape of the tree depends on the point count only, so every array is sized here.
    const int64_t node_count = size_ > 0 ? NodeCount(size_) : 0;
    const int64_t leaf_count = (node_count + 1) / 2;
    nodes_.assign(node_count, Node());
    cells_.assign(node_count, Box());
    leaf_nodes_.assign(leaf_count, -1);
    xs_.assign(leaf_count * kLeafSlots, std::numeric_limits<T>::infinity());
    ys_.assign(leaf_count * kLeafSlots, std::numeric_limits<T>::infinity());
    zs_.assign(leaf_count * kLeafSlots, std::numeric_limits<T>::infinity());
    index_.assign(leaf_count * kLeafSlots, -1);
    if (size_ == 0) return;
    Box cell;
    for (int d = 0; d < 4; ++d) {
      cell.lo[d] = -std::numeric_limits<T>::infinity();
      cell.hi[d] = std::numeric_limits<T>::infinity();
    }
    BuildNode(records.data(), 0, size_, 0, 0, -1, cell);
  }

  // Number of (finite) points in the tree.
  int64_t size() const { return size_; }

  // Tree slot of the input point `i`, or -1 when it was not finite.
  int32_t PositionOf(int64_t i) const { return position_of_[i]; }

  // Input index of the point in slot `pos`.
  int32_t IndexAt(int32_t pos) const { return index_[pos]; }

  T X(int32_t pos) const { return xs_[pos]; }
  T Y(int32_t pos) const { return ys_[pos]; }
  T Z(int32_t pos) const { return zs_[pos]; }

  // Squared distance from (qx, qy, qz) to the point in slot `pos`.
  T Distance2(T qx, T qy, T qz, int32_t pos) const {
    const T dx = xs_[pos] - qx, dy = ys_[pos] - qy, dz = zs_[pos] - qz;
    return dx * dx + dy * dy + dz * dz;
  }

  // The slot of the nearest neighbour of the finite query point (qx, qy, qz), or -1 if the
  // tree is empty; its squared distance goes to *dist2. `hint` (a slot or -1) is where the
  // search starts; it changes the speed, not the answer (except between exactly equidistant
  // points). With `relocate`, a hint whose leaf cell does not hold the query only says where to
  // look from: the search climbs to the lowest ancestor whose cell holds the query and walks
  // down to the leaf whose cell holds it, and starts there. That is cheaper for guesses that
  // may be far off (ICP's first search: same pixel of another frame's cloud), and costs little
  // for good ones; for the previous iteration's match the plain climb measured faster.
  int32_t Nearest(T qx, T qy, T qz, int32_t hint, T* dist2, bool relocate = false) const {
    if (size_ == 0) {
      *dist2 = std::numeric_limits<T>::infinity();
      return -1;
    }
    const T q[4] = {qx, qy, qz, T(0)};  // The padding lane, see internal::Box.
    T best = std::numeric_limits<T>::infinity();
    int32_t pos = -1;
    if (hint < 0) {
      SearchDown(0, q, &best, &pos);
    } else {
      int32_t node = leaf_nodes_[hint / kLeafSlots];
      if (relocate && !InsideCell(node, q)) {
        do {
          node = nodes_[node].parent;
        } while (node != 0 && !InsideCell(node, q));
        // Every point of a cell lies in one of its children's cells (they overlap in the gap).
        while (nodes_[node].right >= 0) {
          node = InsideCell(node + 1, q) ? node + 1 : nodes_[node].right;
        }
      }
      Scan(nodes_[node].begin, q, &best, &pos);
      while (node != 0 && !BallInsideCell(node, q, best)) {
        const int32_t parent = nodes_[node].parent;
        const int32_t sibling = node == parent + 1 ? nodes_[parent].right : parent + 1;
        if (BoxDistance2(sibling, q) <= best * kSlack) SearchDown(sibling, q, &best, &pos);
        node = parent;
      }
    }
    *dist2 = best;
    return pos;
  }

 private:
  using Box = internal::Box<T>;

  struct Node {
    Box box;          // Bounding box of the node's points.
    int32_t parent;   // -1 for the root.
    int32_t right;    // Inner node: the right child (the left child is the next node); leaf: -1.
    int32_t begin;    // Leaf: its first slot.
  };

  // A node's cell (cells_) is the region of space whose points can only belong to it: the
  // intersection of the half-spaces of its ancestors' splits (the left child's side is
  // x_d < the right child's smallest x_d, and the other way round; the sides overlap in the
  // gap between the children, which holds no point).

  // Extra room in every pruning test: bounds and point distances round differently, and a
  // bound that is an ulp too high must not hide the true neighbour.
  static constexpr T kSlack = T(1) + T(16) * std::numeric_limits<T>::epsilon();

  struct Record {
    T x[3];
    int32_t index;
  };

  // Nodes of a subtree over `count` points: leaves hold at most kLeafSlots, inner nodes split
  // their points count / 2 : count - count / 2.
  static int64_t NodeCount(int64_t count) {
    if (count <= kLeafSlots) return 1;
    return 1 + NodeCount(count / 2) + NodeCount(count - count / 2);
  }

  void BuildNode(Record* records, int64_t begin, int64_t end, int32_t node_index,
                 int32_t first_slot, int32_t parent, const Box& cell) {
    cells_[node_index] = cell;
    Node node;
    node.parent = parent;
    node.right = -1;
    node.begin = -1;
    T* lo = node.box.lo;
    T* hi = node.box.hi;
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::numeric_limits<T>::infinity();
      hi[d] = -std::numeric_limits<T>::infinity();
    }
    lo[3] = -std::numeric_limits<T>::infinity();
    hi[3] = std::numeric_limits<T>::infinity();
    for (int64_t k = begin; k < end; ++k) {
      for (int d = 0; d < 3; ++d) {
        lo[d] = std::min(lo[d], records[k].x[d]);
        hi[d] = std::max(hi[d], records[k].x[d]);
      }
    }
    const int64_t count = end - begin;
    if (count <= kLeafSlots) {
      // Slots past `count` keep their +inf padding: no finite query is nearest to them.
      node.begin = first_slot;
      leaf_nodes_[first_slot / kLeafSlots] = node_index;
      for (int64_t k = 0; k < count; ++k) {
        const Record& r = records[begin + k];
        const int32_t slot = first_slot + static_cast<int32_t>(k);
        xs_[slot] = r.x[0];
        ys_[slot] = r.x[1];
        zs_[slot] = r.x[2];
        index_[slot] = r.index;
        position_of_[r.index] = slot;
      }
      nodes_[node_index] = node;
      return;
    }
    // Split the widest axis of the bounding box at the median: balanced leaves, short paths.
    int dim = 0;
    for (int d = 1; d < 3; ++d) {
      if (hi[d] - lo[d] > hi[dim] - lo[dim]) dim = d;
    }
    const int64_t mid = begin + count / 2;
    std::nth_element(records + begin, records + mid, records + end,
                     [dim](const Record& a, const Record& b) { return a.x[dim] < b.x[dim]; });
    const T right_min = records[mid].x[dim];
    T left_max = -std::numeric_limits<T>::infinity();
    for (int64_t k = begin; k < mid; ++k) left_max = std::max(left_max, records[k].x[dim]);
    Box left_cell = cell, right_cell = cell;
    left_cell.hi[dim] = right_min;
    right_cell.lo[dim] = left_max;
    const int64_t left_nodes = NodeCount(count / 2);
    const int32_t left_slots = static_cast<int32_t>((left_nodes + 1) / 2 * kLeafSlots);
    node.right = node_index + 1 + static_cast<int32_t>(left_nodes);
    nodes_[node_index] = node;
    BuildNode(records, begin, mid, node_index + 1, first_slot, node_index, left_cell);
    BuildNode(records, mid, end, node.right, first_slot + left_slots, node_index, right_cell);
  }

  void Scan(int32_t first, const T* q, T* best, int32_t* pos) const {
    internal::ScanLeaf<T>(xs_.data() + first, ys_.data() + first, zs_.data() + first, q[0], q[1],
                          q[2], first, best, pos);
  }

  T BoxDistance2(int32_t node_index, const T* q) const {
    return internal::BoxGap2(nodes_[node_index].box, q);
  }

  // True when q lies in the node's cell (on its boundary included).
  bool InsideCell(int32_t node_index, const T* q) const {
    return internal::BoxRoom(cells_[node_index], q) >= 0;
  }

  // True when every point within sqrt(best) of q lies strictly inside the node's cell.
  bool BallInsideCell(int32_t node_index, const T* q, T best) const {
    const T room = internal::BoxRoom(cells_[node_index], q);
    return room > 0 && room * room > best * kSlack;
  }

  // Top-down search of a subtree, nearer child first, pruning boxes farther than the best.
  void SearchDown(int32_t node_index, const T* q, T* best, int32_t* pos) const {
    const Node& node = nodes_[node_index];
    if (node.right < 0) {
      Scan(node.begin, q, best, pos);
      return;
    }
    const int32_t left = node_index + 1;
    const T d_left = BoxDistance2(left, q);
    const T d_right = BoxDistance2(node.right, q);
    if (d_left <= d_right) {
      if (d_left <= *best * kSlack) SearchDown(left, q, best, pos);
      if (d_right <= *best * kSlack) SearchDown(node.right, q, best, pos);
    } else {
      if (d_right <= *best * kSlack) SearchDown(node.right, q, best, pos);
      if (d_left <= *best * kSlack) SearchDown(left, q, best, pos);
    }
  }

  std::vector<Node> nodes_;
  std::vector<Box> cells_;            // Per node, used only when climbing from a hint.
  std::vector<int32_t> leaf_nodes_;   // Leaf ordinal (slot / kLeafSlots) -> node.
  std::vector<T> xs_, ys_, zs_;
  std::vector<int32_t> index_;        // Slot -> input index (-1 for padding).
  std::vector<int32_t> position_of_;  // Input index -> slot (-1 for non-finite points).
  int64_t size_ = 0;
};

}  // namespace vid2depth_icp

#endif  // VID2DEPTH_INDOOR_OPS_ICP_KDTREE_H_
