// Records the TensorFlow version a library is compiled and linked against, as a marker string
// that vid2depth_indoor/ops/_loader.py reads from the file before loading it (a library built for
// another TensorFlow is refused rather than crashing on load). setup.py defines
// VID2DEPTH_TF_VERSION from the tf.__version__ whose tf.sysconfig flags it compiles with (recent
// TensorFlow headers no longer carry the version numbers). Use the macro in exactly one
// translation unit of each op library, with the library's name.
#ifndef VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_
#define VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_

#ifndef VID2DEPTH_TF_VERSION
#error "VID2DEPTH_TF_VERSION is not defined: build the ops through setup.py"
#endif

#define VID2DEPTH_STR_HELPER_(x) #x
#define VID2DEPTH_STR_(x) VID2DEPTH_STR_HELPER_(x)

#define VID2DEPTH_TF_VERSION_STAMP(lib)                                               \
  extern "C" __attribute__((visibility("default"), used)) const char*                 \
      vid2depth_##lib##_tf_version() {                                                \
    static const char kStamp[] =                                                      \
        "VID2DEPTH_TF_VERSION=" VID2DEPTH_STR_(VID2DEPTH_TF_VERSION);                 \
    return kStamp + sizeof("VID2DEPTH_TF_VERSION=") - 1;                              \
  }

#endif  // VID2DEPTH_INDOOR_OPS_VERSION_STAMP_H_
