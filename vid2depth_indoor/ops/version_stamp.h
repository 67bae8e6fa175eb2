// Records the TensorFlow version a library is compiled and linked against, as a marker string
// that vid2depth_indoor/ops/_loader.py reads from the file before loading it (a library built for
// another TensorFlow is refused rather than crashing on load). setup.py defines
// VID2DEPTH_TF_VERSION from the tf.__version__ whose tf.sysconfig flags it compiles with (recent
// TensorFlow headers no longer carry the version numbers). A second marker lists the x86
// instruction-set extensions the compiler was allowed to use (setup.py compiles with
// -march=native by default), by their /proc/cpuinfo names: a library built on another CPU is
// refused on one that lacks any of them, instead of dying of an illegal instruction. Use the
// macro in exactly one translation unit of each op library, with the library's name.
#ifndef VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_
#define VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_

#ifndef VID2DEPTH_TF_VERSION
#error "VID2DEPTH_TF_VERSION is not defined: build the ops through setup.py"
#endif

#define VID2DEPTH_STR_HELPER_(x) #x
#define VID2DEPTH_STR_(x) VID2DEPTH_STR_HELPER_(x)

// The instruction-set marker's pieces: " <cpuinfo flag>" for each extension enabled.
#ifdef __SSE4_1__
#define VID2DEPTH_ISA_SSE4_1_ " sse4_1"
#else
#define VID2DEPTH_ISA_SSE4_1_ ""
#endif
#ifdef __SSE4_2__
#define VID2DEPTH_ISA_SSE4_2_ " sse4_2"
#else
#define VID2DEPTH_ISA_SSE4_2_ ""
#endif
#ifdef __POPCNT__
#define VID2DEPTH_ISA_POPCNT_ " popcnt"
#else
#define VID2DEPTH_ISA_POPCNT_ ""
#endif
#ifdef __AVX__
#define VID2DEPTH_ISA_AVX_ " avx"
#else
#define VID2DEPTH_ISA_AVX_ ""
#endif
#ifdef __AVX2__
#define VID2DEPTH_ISA_AVX2_ " avx2"
#else
#define VID2DEPTH_ISA_AVX2_ ""
#endif
#ifdef __FMA__
#define VID2DEPTH_ISA_FMA_ " fma"
#else
#define VID2DEPTH_ISA_FMA_ ""
#endif
#ifdef __F16C__
#define VID2DEPTH_ISA_F16C_ " f16c"
#else
#define VID2DEPTH_ISA_F16C_ ""
#endif
#ifdef __BMI__
#define VID2DEPTH_ISA_BMI_ " bmi1"
#else
#define VID2DEPTH_ISA_BMI_ ""
#endif
#ifdef __BMI2__
#define VID2DEPTH_ISA_BMI2_ " bmi2"
#else
#define VID2DEPTH_ISA_BMI2_ ""
#endif
#ifdef __LZCNT__
#define VID2DEPTH_ISA_LZCNT_ " abm"
#else
#define VID2DEPTH_ISA_LZCNT_ ""
#endif
#ifdef __MOVBE__
#define VID2DEPTH_ISA_MOVBE_ " movbe"
#else
#define VID2DEPTH_ISA_MOVBE_ ""
#endif
#ifdef __ADX__
#define VID2DEPTH_ISA_ADX_ " adx"
#else
#define VID2DEPTH_ISA_ADX_ ""
#endif
#ifdef __SHA__
#define VID2DEPTH_ISA_SHA_ " sha_ni"
#else
#define VID2DEPTH_ISA_SHA_ ""
#endif
#ifdef __GFNI__
#define VID2DEPTH_ISA_GFNI_ " gfni"
#else
#define VID2DEPTH_ISA_GFNI_ ""
#endif
#ifdef __VAES__
#define VID2DEPTH_ISA_VAES_ " vaes"
#else
#define VID2DEPTH_ISA_VAES_ ""
#endif
#ifdef __VPCLMULQDQ__
#define VID2DEPTH_ISA_VPCLMULQDQ_ " vpclmulqdq"
#else
#define VID2DEPTH_ISA_VPCLMULQDQ_ ""
#endif
#ifdef __AVXVNNI__
#define VID2DEPTH_ISA_AVXVNNI_ " avx_vnni"
#else
#define VID2DEPTH_ISA_AVXVNNI_ ""
#endif
#ifdef __AVX512F__
#define VID2DEPTH_ISA_AVX512F_ " avx512f"
#else
#define VID2DEPTH_ISA_AVX512F_ ""
#endif
#ifdef __AVX512DQ__
#define VID2DEPTH_ISA_AVX512DQ_ " avx512dq"
#else
#define VID2DEPTH_ISA_AVX512DQ_ ""
#endif
#ifdef __AVX512CD__
#define VID2DEPTH_ISA_AVX512CD_ " avx512cd"
#else
#define VID2DEPTH_ISA_AVX512CD_ ""
#endif
#ifdef __AVX512BW__
#define VID2DEPTH_ISA_AVX512BW_ " avx512bw"
#else
#define VID2DEPTH_ISA_AVX512BW_ ""
#endif
#ifdef __AVX512VL__
#define VID2DEPTH_ISA_AVX512VL_ " avx512vl"
#else
#define VID2DEPTH_ISA_AVX512VL_ ""
#endif
#ifdef __AVX512IFMA__
#define VID2DEPTH_ISA_AVX512IFMA_ " avx512ifma"
#else
#define VID2DEPTH_ISA_AVX512IFMA_ ""
#endif
#ifdef __AVX512VBMI__
#define VID2DEPTH_ISA_AVX512VBMI_ " avx512vbmi"
#else
#define VID2DEPTH_ISA_AVX512VBMI_ ""
#endif
#ifdef __AVX512VBMI2__
#define VID2DEPTH_ISA_AVX512VBMI2_ " avx512_vbmi2"
#else
#define VID2DEPTH_ISA_AVX512VBMI2_ ""
#endif
#ifdef __AVX512VNNI__
#define VID2DEPTH_ISA_AVX512VNNI_ " avx512_vnni"
#else
#define VID2DEPTH_ISA_AVX512VNNI_ ""
#endif
#ifdef __AVX512BITALG__
#define VID2DEPTH_ISA_AVX512BITALG_ " avx512_bitalg"
#else
#define VID2DEPTH_ISA_AVX512BITALG_ ""
#endif
#ifdef __AVX512VPOPCNTDQ__
#define VID2DEPTH_ISA_AVX512VPOPCNTDQ_ " avx512_vpopcntdq"
#else
#define VID2DEPTH_ISA_AVX512VPOPCNTDQ_ ""
#endif
#ifdef __AVX512BF16__
#define VID2DEPTH_ISA_AVX512BF16_ " avx512_bf16"
#else
#define VID2DEPTH_ISA_AVX512BF16_ ""
#endif
#ifdef __AVX512FP16__
#define VID2DEPTH_ISA_AVX512FP16_ " avx512_fp16"
#else
#define VID2DEPTH_ISA_AVX512FP16_ ""
#endif
#ifdef __AVX512VP2INTERSECT__
#define VID2DEPTH_ISA_AVX512VP2INTERSECT_ " avx512_vp2intersect"
#else
#define VID2DEPTH_ISA_AVX512VP2INTERSECT_ ""
#endif
#ifdef __AMX_TILE__
#define VID2DEPTH_ISA_AMX_TILE_ " amx_tile"
#else
#define VID2DEPTH_ISA_AMX_TILE_ ""
#endif
#ifdef __AMX_BF16__
#define VID2DEPTH_ISA_AMX_BF16_ " amx_bf16"
#else
#define VID2DEPTH_ISA_AMX_BF16_ ""
#endif
#ifdef __AMX_INT8__
#define VID2DEPTH_ISA_AMX_INT8_ " amx_int8"
#else
#define VID2DEPTH_ISA_AMX_INT8_ ""
#endif
#define VID2DEPTH_ISA_LIST_ VID2DEPTH_ISA_SSE4_1_ VID2DEPTH_ISA_SSE4_2_ VID2DEPTH_ISA_POPCNT_ \
  VID2DEPTH_ISA_AVX_ VID2DEPTH_ISA_AVX2_ VID2DEPTH_ISA_FMA_ VID2DEPTH_ISA_F16C_ \
  VID2DEPTH_ISA_BMI_ VID2DEPTH_ISA_BMI2_ VID2DEPTH_ISA_LZCNT_ VID2DEPTH_ISA_MOVBE_ \
  VID2DEPTH_ISA_ADX_ VID2DEPTH_ISA_SHA_ VID2DEPTH_ISA_GFNI_ VID2DEPTH_ISA_VAES_ \
  VID2DEPTH_ISA_VPCLMULQDQ_ VID2DEPTH_ISA_AVXVNNI_ VID2DEPTH_ISA_AVX512F_ \
  VID2DEPTH_ISA_AVX512DQ_ VID2DEPTH_ISA_AVX512CD_ VID2DEPTH_ISA_AVX512BW_ \
  VID2DEPTH_ISA_AVX512VL_ VID2DEPTH_ISA_AVX512IFMA_ VID2DEPTH_ISA_AVX512VBMI_ \
  VID2DEPTH_ISA_AVX512VBMI2_ VID2DEPTH_ISA_AVX512VNNI_ VID2DEPTH_ISA_AVX512BITALG_ \
  VID2DEPTH_ISA_AVX512VPOPCNTDQ_ VID2DEPTH_ISA_AVX512BF16_ VID2DEPTH_ISA_AVX512FP16_ \
  VID2DEPTH_ISA_AVX512VP2INTERSECT_ VID2DEPTH_ISA_AMX_TILE_ VID2DEPTH_ISA_AMX_BF16_ \
  VID2DEPTH_ISA_AMX_INT8_

#define VID2DEPTH_TF_VERSION_STAMP(lib)                                               \
  extern "C" __attribute__((visibility("default"), used)) const char*                 \
      vid2depth_##lib##_tf_version() {                                                \
    static const char kStamp[] =                                                      \
        "VID2DEPTH_TF_VERSION=" VID2DEPTH_STR_(VID2DEPTH_TF_VERSION);                 \
    return kStamp + sizeof("VID2DEPTH_TF_VERSION=") - 1;                              \
  }                                                                                   \
  extern "C" __attribute__((visibility("default"), used)) const char*                 \
      vid2depth_##lib##_isa() {                                                       \
    static const char kStamp[] = "VID2DEPTH_ISA=" VID2DEPTH_ISA_LIST_ ";";            \
    return kStamp + sizeof("VID2DEPTH_ISA=") - 1;                                     \
  }

#endif  // VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_
