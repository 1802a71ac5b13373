#pragma once
// The C interface of the image-codec module (libscalehp_imgcodecs.so): OpenCV's
// imgcodecs, for the formats the engine does not decode itself (everything but
// JPEG and PNG). libopencv_imgcodecs brings GDAL and some hundred libraries
// with it (GDCM, libheif, GnuTLS, ...); linked into the engine, resolving them
// took ~90 ms at every start of every command and of every application. The
// engine loads the module on the first image that needs it (image.cpp).
//
// `out` is a cv::Mat*; it is left empty where OpenCV does not decode the
// image. A cv::Exception is caught here: 0 is returned then, with its message
// in err (err_size bytes, NUL-terminated). 1 otherwise, err then holding what
// OpenCV printed to std::cerr about an image it left empty ("can't read
// header"), or "". Nothing of OpenCV's reaches std::cerr unless it decoded.
#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

// cv::imdecode(bytes, IMREAD_UNCHANGED).
int scalehp_imgcodecs_decode(const unsigned char* bytes, size_t size, void* out, char* err, size_t err_size);
// cv::imread(path, IMREAD_UNCHANGED): for the formats OpenCV decodes only from a file.
int scalehp_imgcodecs_read(const char* path, void* out, char* err, size_t err_size);

#ifdef __cplusplus
}
#endif
