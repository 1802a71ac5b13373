#include "image.h"

#include <dlfcn.h>
#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <csetjmp>
#include <cstdio>
#include <cstdlib>
#include <cstring>
// jpeglib.h needs FILE and size_t declared before it.
#include <jpeglib.h>
#include <png.h>

#include <filesystem>
#include <opencv2/imgproc.hpp>
#include <string_view>
#include <utility>

#include "codecs/scalehp_imgcodecs.h"
#include "error.h"
#include "file_bytes.h"
#include "number_text.h"

namespace scalehp {
namespace {

const float kMean[3] = {0.485f, 0.456f, 0.406f};
const float kStd[3] = {0.229f, 0.224f, 0.225f};

bool is_jpeg(const std::vector<uint8_t>& b) { return b.size() >= 3 && b[0] == 0xff && b[1] == 0xd8 && b[2] == 0xff; }

bool is_png(const std::vector<uint8_t>& b) {
  static const uint8_t sig[8] = {0x89, 'P', 'N', 'G', 0x0d, 0x0a, 0x1a, 0x0a};
  return b.size() >= 8 && std::equal(sig, sig + 8, b.begin());
}

// A JP2 file's signature box.
bool is_jp2(const std::vector<uint8_t>& b) {
  static const uint8_t sig[12] = {0, 0, 0, 0x0c, 'j', 'P', ' ', ' ', '\r', '\n', 0x87, '\n'};
  return b.size() >= 12 && std::equal(sig, sig + 12, b.begin());
}

// The big-endian number in b[i, i + bytes).
uint32_t be(const std::vector<uint8_t>& b, size_t i, int bytes) {
  uint32_t v = 0;
  for (int k = 0; k < bytes; ++k) v = v << 8 | b[i + size_t(k)];
  return v;
}

// Calls visit(marker, at, length) for each segment of a JPEG's header, after
// its SOI and up to its scan (`at`: the segment's 0xff; `length`: its length
// field, which counts itself and lies within the file), until visit returns
// true or the header is cut short or malformed.
template <typename Visit>
void for_each_jpeg_segment(const std::vector<uint8_t>& b, Visit visit) {
  for (size_t i = 2; i + 4 <= b.size();) {
    if (b[i] != 0xff) return;
    const uint8_t m = b[i + 1];
    if (m == 0xff) {  // fill byte
      ++i;
      continue;
    }
    if (m == 0xda || m == 0xd9) return;  // the scan or the end
    const size_t len = be(b, i + 2, 2);
    if (len < 2 || i + 2 + len > b.size() || visit(m, i, len)) return;
    i += 2 + len;
  }
}

// Whether a JPEG has its EOI marker: a file cut short does not, and libjpeg
// would decode it into a grey-filled image with only a warning. Most files end
// with it (or with padding after it); where the last 4 KiB do not hold it, the
// file is walked as libjpeg reads it: segment by segment, each scan's
// entropy-coded data skipped to the next marker (not a stuffed 0xff00 or an
// RSTn), stray bytes skipped to the next 0xff. Bytes after the EOI are not the
// image's: phones append a video to a "motion photo" there, megabytes of it.
// (Walked always, a scan damaged into a fake marker would read as a cut; it is
// libjpeg's to name.)
bool jpeg_has_end_marker(const std::vector<uint8_t>& b) {
  const size_t from = b.size() > 4096 ? b.size() - 4096 : 2;
  for (size_t i = b.size() - 1; i > from; --i)
    if (b[i - 1] == 0xff && b[i] == 0xd9) return true;
  auto next_ff = [&](size_t from) {
    const void* p = from < b.size() ? std::memchr(b.data() + from, 0xff, b.size() - from) : nullptr;
    return p ? size_t(static_cast<const uint8_t*>(p) - b.data()) : b.size();
  };
  for (size_t i = 2; i + 2 <= b.size();) {
    if (b[i] != 0xff) {
      i = next_ff(i);
      continue;
    }
    const uint8_t m = b[i + 1];
    if (m == 0xd9) return true;
    if (m == 0xff || m == 0x00) {  // a fill byte; a stuffed zero out of place
      ++i;
      continue;
    }
    if (m == 0x01 || (m >= 0xd0 && m <= 0xd8)) {  // TEM, RSTn, SOI: no length
      i += 2;
      continue;
    }
    if (i + 4 > b.size()) return false;
    const size_t len = be(b, i + 2, 2);
    if (len < 2 || i + 2 + len > b.size()) return false;
    i += 2 + len;
    if (m != 0xda) continue;
    while ((i = next_ff(i)) + 1 < b.size()) {  // the scan's data, to the next marker
      const uint8_t c = b[i + 1];
      if (c != 0x00 && c != 0xff && !(c >= 0xd0 && c <= 0xd7)) break;
      i += c == 0xff ? 1 : 2;
    }
  }
  return false;
}

// The entry for `tag` in the first image directory of the TIFF-format block
// b[at, at + n) (a TIFF file, or the EXIF block of a JPEG or PNG): its
// offset from `at`, or 0 where the block is malformed or has no such entry.
// u16/u32 read the block's numbers in its byte order.
struct TiffBlock {
  const uint8_t* t;
  size_t n;
  bool little;

  uint32_t u16(size_t i) const { return little ? t[i] | t[i + 1] << 8 : t[i] << 8 | t[i + 1]; }
  uint32_t u32(size_t i) const { return little ? u16(i) | u16(i + 2) << 16 : u16(i) << 16 | u16(i + 2); }

  size_t entry(uint32_t tag) const {
    if (u16(2) != 42) return 0;
    const size_t ifd = u32(4);
    if (ifd > n - 2) return 0;
    const size_t entries = u16(ifd);
    for (size_t e = 0; e < entries && ifd + 2 + 12 * (e + 1) <= n; ++e) {
      const size_t i = ifd + 2 + 12 * e;  // tag, type, count, value
      if (u16(i) == tag) return i;
    }
    return 0;
  }
};

// The TIFF-format block b[at, at + n), or false where it does not start as one.
bool tiff_block(const std::vector<uint8_t>& b, size_t at, size_t n, TiffBlock* block) {
  if (n < 8 || at + n > b.size()) return false;
  const uint8_t* t = b.data() + at;
  const bool little = t[0] == 'I' && t[1] == 'I';
  if (!little && !(t[0] == 'M' && t[1] == 'M')) return false;
  *block = TiffBlock{t, n, little};
  return true;
}

// The orientation tag (0x0112) of the first image directory of a TIFF-format
// EXIF block b[at, at + n): 1-8, or 1 where it is absent or not one of those.
int tiff_orientation(const std::vector<uint8_t>& b, size_t at, size_t n) {
  TiffBlock t;
  if (!tiff_block(b, at, n, &t)) return 1;
  const size_t i = t.entry(0x0112);
  if (i == 0) return 1;
  const uint32_t v = t.u16(i + 2) == 3 && t.u32(i + 4) == 1 ? t.u16(i + 8) : 1;  // one SHORT
  return v >= 1 && v <= 8 ? int(v) : 1;
}

// The little-endian number in b[i, i + bytes).
uint32_t le(const std::vector<uint8_t>& b, size_t i, int bytes) {
  uint32_t v = 0;
  for (int k = bytes - 1; k >= 0; --k) v = v << 8 | b[i + size_t(k)];
  return v;
}

// Whether b[i, ...) holds the bytes of `s` (compared as unsigned: "\xff" is 255; a
// signature with a NUL byte is given as a std::string_view of its length).
bool starts_with(const std::vector<uint8_t>& b, size_t i, std::string_view s) {
  return b.size() >= i + s.size() && std::equal(s.begin(), s.end(), b.begin() + long(i),
                                                [](char c, uint8_t x) { return uint8_t(c) == x; });
}

bool is_webp(const std::vector<uint8_t>& b) { return starts_with(b, 0, "RIFF") && starts_with(b, 8, "WEBP"); }

// Either byte order: "II*\0" or "MM\0*".
bool is_tiff(const std::vector<uint8_t>& b) {
  return starts_with(b, 0, "II*") || (starts_with(b, 0, "MM") && b.size() >= 4 && b[2] == 0 && b[3] == '*');
}

// A JPEG 2000 codestream at b[i]: its SOC marker, then the SIZ marker.
bool is_j2k(const std::vector<uint8_t>& b, size_t i = 0) { return starts_with(b, i, "\xff\x4f\xff\x51"); }

// Up to 10 decimal digits at b[*i] into *v, *i moved past them; how many there were.
size_t read_digits(const std::vector<uint8_t>& b, size_t* i, int64_t* v) {
  size_t digits = 0;
  for (*v = 0; *i < b.size() && std::isdigit(b[*i]) && digits < 10; ++*i, ++digits)
    *v = *v * 10 + (b[*i] - '0');
  return digits;
}

// The header of a PNM (P1-P6) or PFM (PF, Pf) file. Its numbers are decimal,
// with blanks and # comments between them: width, height, then the maximum
// sample value (none in P1 and P4; PFM has a scale there), and one blank ends it.
struct PnmHeader {
  char kind = 0;  // the digit or letter after the P
  int64_t width = 0, height = 0, maxval = 1;
  size_t pixels = 0;  // where the samples start
};

// False where `b` is not one, or its header is cut short or malformed.
bool pnm_header(const std::vector<uint8_t>& b, PnmHeader* p) {
  if (b.size() < 2 || b[0] != 'P') return false;
  p->kind = char(b[1]);
  if (!((p->kind >= '1' && p->kind <= '6') || p->kind == 'F' || p->kind == 'f')) return false;
  size_t i = 2;
  auto blanks = [&] {
    for (;;) {
      while (i < b.size() && std::isspace(b[i])) ++i;
      if (i >= b.size() || b[i] != '#') return;
      while (i < b.size() && b[i] != '\n' && b[i] != '\r') ++i;
    }
  };
  auto number = [&](int64_t* v) {  // at most 10 digits, then a blank
    blanks();
    return read_digits(b, &i, v) > 0 && i < b.size() && std::isspace(b[i]);
  };
  if (!number(&p->width) || !number(&p->height)) return false;
  if (p->kind == 'F' || p->kind == 'f') {  // the scale: any token
    blanks();
    const size_t start = i;
    while (i < b.size() && !std::isspace(b[i])) ++i;
    if (i == start || i >= b.size()) return false;
  } else if (p->kind != '1' && p->kind != '4' && !number(&p->maxval)) {
    return false;
  }
  p->pixels = i + 1;
  return true;
}

// Where a JPEG 2000 file's SIZ marker segment starts (at its 0xff), whole: right
// after the codestream's SOC, in a raw codestream or in a JP2 file's contiguous
// codestream box (found among its top-level boxes); 0 where there is none.
size_t jpeg2000_siz(const std::vector<uint8_t>& b) {
  size_t at = 0;  // the codestream
  if (is_jp2(b)) {
    at = b.size();
    for (size_t i = 0;
         i + 8 <= b.size();) {  // boxes: length (with its header; 1: 64 bits follow, 0: to the end), type
      uint64_t length = be(b, i, 4), header = 8;
      if (length == 1) {
        if (i + 16 > b.size()) break;
        length = uint64_t(be(b, i + 8, 4)) << 32 | be(b, i + 12, 4), header = 16;
      } else if (length == 0) {
        length = b.size() - i;
      }
      if (length < header || length > b.size() - i) break;
      if (starts_with(b, i + 4, "jp2c")) {
        at = i + size_t(header);
        break;
      }
      i += size_t(length);
    }
  }
  if (!is_j2k(b, at) || b.size() - at < 2 + 2 + 38) return 0;
  return at + 2;
}

}  // namespace

bool peek_image_size(const std::vector<uint8_t>& b, int64_t* w, int64_t* h) {
  if (is_png(b)) {
    if (b.size() < 24) return false;
    *w = be(b, 16, 4), *h = be(b, 20, 4);
    return true;
  }
  if (is_jpeg(b)) {
    bool found = false;
    for_each_jpeg_segment(b, [&](uint8_t m, size_t i, size_t len) {
      if (m < 0xc0 || m > 0xcf || m == 0xc4 || m == 0xc8 || m == 0xcc || len < 7) return false;  // not a SOF
      *h = be(b, i + 5, 2), *w = be(b, i + 7, 2);
      return found = true;
    });
    return found;
  }
  if (starts_with(b, 0, "BM") && b.size() >= 26) {
    const uint32_t header = le(b, 14, 4);
    if (header == 12) {  // OS/2 BITMAPCOREHEADER: 16-bit sizes
      *w = le(b, 18, 2), *h = le(b, 20, 2);
    } else {  // BITMAPINFOHEADER and its successors: signed 32-bit sizes, height < 0 top-down
      *w = std::abs(int64_t(int32_t(le(b, 18, 4)))), *h = std::abs(int64_t(int32_t(le(b, 22, 4))));
    }
    return true;
  }
  if (is_webp(b) && b.size() >= 30) {
    if (starts_with(b, 12, "VP8X")) {  // extended: canvas size minus one, 24 bits each
      *w = int64_t(le(b, 24, 3)) + 1, *h = int64_t(le(b, 27, 3)) + 1;
      return true;
    }
    if (starts_with(b, 12, "VP8L") && b[20] == 0x2f) {  // lossless: 14 bits each, minus one
      const uint32_t bits = le(b, 21, 4);
      *w = (bits & 0x3fff) + 1, *h = (bits >> 14 & 0x3fff) + 1;
      return true;
    }
    if (starts_with(b, 12, "VP8 ") && b[23] == 0x9d && b[24] == 0x01 && b[25] == 0x2a) {  // lossy key frame
      *w = le(b, 26, 2) & 0x3fff, *h = le(b, 28, 2) & 0x3fff;
      return true;
    }
    return false;
  }
  if (is_tiff(b)) {
    TiffBlock t;
    if (!tiff_block(b, 0, b.size(), &t)) return false;
    uint32_t size[2];
    for (int k = 0; k < 2; ++k) {  // ImageWidth, ImageLength: one SHORT or LONG
      const size_t i = t.entry(256 + uint32_t(k));
      if (i == 0 || t.u32(i + 4) != 1) return false;
      const uint32_t type = t.u16(i + 2);
      if (type != 3 && type != 4) return false;
      size[k] = type == 3 ? t.u16(i + 8) : t.u32(i + 8);
    }
    *w = size[0], *h = size[1];
    return true;
  }
  if (const size_t siz = jpeg2000_siz(b)) {  // the codestream's image area, less its offset
    *w = int64_t(be(b, siz + 6, 4)) - be(b, siz + 14, 4),
    *h = int64_t(be(b, siz + 10, 4)) - be(b, siz + 18, 4);
    return true;
  }
  if (starts_with(b, 0, "\x76\x2f\x31\x01") && b.size() >= 8) {  // OpenEXR: its (first part's) data window
    for (size_t i = 8; i < b.size() && b[i] != 0;) {             // attributes: name, type, size, value
      const auto name_end = std::find(b.begin() + long(i), b.end(), 0);
      const auto type_end = name_end == b.end() ? b.end() : std::find(name_end + 1, b.end(), 0);
      if (type_end == b.end() || b.end() - type_end < 5) return false;
      const size_t value = size_t(type_end - b.begin()) + 5, size = le(b, value - 4, 4);
      if (size > b.size() - value) return false;
      if (std::string(b.begin() + long(i), name_end) == "dataWindow") {
        if (std::string(name_end + 1, type_end) != "box2i" || size != 16) return false;
        const auto at = [&](size_t k) { return int64_t(int32_t(le(b, value + 4 * k, 4))); };
        *w = at(2) - at(0) + 1, *h = at(3) - at(1) + 1;
        return true;
      }
      i = value + size;
    }
    return false;
  }
  if (b.size() >= 12 && be(b, 0, 4) == 0x59a66a95) {  // Sun raster
    *w = be(b, 4, 4), *h = be(b, 8, 4);
    return true;
  }
  if (PnmHeader p; pnm_header(b, &p)) {
    *w = p.width, *h = p.height;
    return true;
  }
  if (starts_with(b, 0, "#?")) {  // Radiance HDR: lines, a blank one, then "-Y height +X width"
    static const char kBlank[] = "\n\n";
    size_t i = size_t(std::search(b.begin(), b.end(), kBlank, kBlank + 2) - b.begin()) + 2;
    auto number = [&](const char* before, int64_t* v) {  // at most 10 digits
      if (!starts_with(b, i, before)) return false;
      i += std::strlen(before);
      return read_digits(b, &i, v) > 0;
    };
    int64_t y = 0, x = 0;
    if (i > b.size() || !number("-Y ", &y) || !number(" +X ", &x) || !starts_with(b, i, "\n")) return false;
    *w = x, *h = y;
    return true;
  }
  return false;
}

namespace {

// The EXIF orientation of a JPEG (its first APP1 segment that starts "Exif")
// or a PNG (its eXIf chunk before the image data); 1 for other files.
int exif_orientation(const std::vector<uint8_t>& b) {
  if (is_jpeg(b)) {
    static const char kExif[6] = {'E', 'x', 'i', 'f', 0, 0};
    int o = 1;
    for_each_jpeg_segment(b, [&](uint8_t m, size_t i, size_t len) {
      if (m != 0xe1 || len < 8 || !std::equal(kExif, kExif + 6, b.begin() + long(i) + 4)) return false;
      o = tiff_orientation(b, i + 10, len - 8);
      return true;
    });
    return o;
  }
  if (is_png(b)) {
    for (size_t i = 8; i + 12 <= b.size();) {
      const size_t len = be(b, i, 4);
      if (len > b.size() - i - 12) return 1;
      const uint32_t type = be(b, i + 4, 4);
      if (type == 0x49444154 || type == 0x49454e44) return 1;          // IDAT, IEND
      if (type == 0x65584966) return tiff_orientation(b, i + 8, len);  // eXIf
      i += 12 + len;
    }
  }
  return 1;
}

// Turns decoded pixels the way EXIF orientation `o` says the image is shown
// (row 0 / column 0 at: 1 top/left, 2 top/right, 3 bottom/right, 4 bottom/left,
// 5 left/top, 6 right/top, 7 right/bottom, 8 left/bottom).
void apply_orientation(cv::Mat& img, int o) {
  if (o >= 5) cv::transpose(img, img);
  switch (o) {
    case 2:
    case 6:
      cv::flip(img, img, 1);
      break;
    case 3:
    case 7:
      cv::flip(img, img, -1);
      break;
    case 4:
    case 8:
      cv::flip(img, img, 0);
      break;
    default:
      break;
  }
}

const char* orientation_note(int o) {
  static const char* kNotes[9] = {"",
                                  "",
                                  "EXIF orientation 2 applied (mirrored)",
                                  "EXIF orientation 3 applied (rotated 180 degrees)",
                                  "EXIF orientation 4 applied (flipped upside down)",
                                  "EXIF orientation 5 applied (transposed)",
                                  "EXIF orientation 6 applied (rotated 90 degrees clockwise)",
                                  "EXIF orientation 7 applied (transposed the other way)",
                                  "EXIF orientation 8 applied (rotated 90 degrees counter-clockwise)"};
  return kNotes[o];
}

}  // namespace

const char* video_format(const std::vector<uint8_t>& b) {
  const auto at = [&](size_t i, std::string_view s) { return starts_with(b, i, s); };
  if (at(4, "ftyp")) {  // ISO base media: the video brands (HEIF, AVIF and CR3 are images)
    for (const char* brand :
         {"isom", "iso2", "iso4", "iso5", "iso6", "mp41", "mp42", "avc1", "qt  ", "M4V ", "M4VH",
          "M4VP", "3gp4", "3gp5", "3gp6", "3g2a", "MSNV", "dash", "f4v ", "mmp4", "XAVC"})
      if (at(8, brand)) return "an MP4/QuickTime video";
    return nullptr;
  }
  if (at(4, "moov") || at(4, "mdat") || at(4, "wide"))
    return "an MP4/QuickTime video";  // QuickTime without ftyp
  if (at(0, "RIFF") && at(8, "AVI ")) return "an AVI video";
  if (at(0, "\x1a\x45\xdf\xa3")) return "a Matroska/WebM video";
  for (size_t lead : {0, 4})  // 188-byte packets (Blu-ray's M2TS prefixes each with 4 bytes); not a GIF's "G"
    if (!at(0, "GIF8") && b.size() > lead + 2 * (188 + lead) && b[lead] == 0x47 &&
        b[lead + 188 + lead] == 0x47 && b[lead + 2 * (188 + lead)] == 0x47)
      return "an MPEG transport stream (a video)";
  if (at(0, std::string_view("\0\0\x01\xba", 4))) return "an MPEG program stream (a video)";
  if (at(0, std::string_view("\0\0\x01\xb3", 4))) return "an MPEG video stream";
  if (at(0, "FLV\x01")) return "a Flash video";
  if (at(0, "\x30\x26\xb2\x75\x8e\x66\xcf\x11")) return "an ASF/WMV video";
  if (at(0, "OggS")) return "an Ogg file (a video or audio)";
  return nullptr;
}

namespace {

// The name of a common format that OpenCV's decoders do not read, from its
// signature (phones save HEIC; GIF and AVIF come from the web); null if none.
const char* undecodable_format(const std::vector<uint8_t>& b) {
  auto at = [&](size_t i, const char* s) { return starts_with(b, i, s); };
  if (at(0, "GIF87a") || at(0, "GIF89a")) return "a GIF image";
  if (at(4, "ftyp")) {  // ISO base media: the brand says which
    for (const char* brand : {"heic", "heix", "hevc", "heim", "heis", "mif1", "msf1"})
      if (at(8, brand)) return "a HEIF/HEIC image";
    if (at(8, "avif") || at(8, "avis")) return "an AVIF image";
  }
  if (at(0, "\xff\x0a") || at(4, "JXL ")) return "a JPEG XL image";
  if (at(0, "8BPS")) return "a Photoshop document";
  return nullptr;
}

// `img` (samples of type T) with every sample mapped to 8 bits by `f`.
template <typename T, typename F>
cv::Mat to_8_bits(const cv::Mat& img, F f) {
  cv::Mat to(img.size(), CV_MAKETYPE(CV_8U, img.channels()));
  for (int y = 0; y < img.rows; ++y) {
    const T* src = img.ptr<T>(y);
    uint8_t* dst = to.ptr<uint8_t>(y);
    for (int x = 0; x < img.cols * img.channels(); ++x) dst[x] = f(src[x]);
  }
  return to;
}

// w * h > kMaxImagePixels, without the product: a header's sizes may each be up to 2^32.
bool too_many_pixels(int64_t w, int64_t h) { return w > 0 && h > kMaxImagePixels / w; }

// Whether a w x h image is more than the engine accepts: refuse_huge's test, for the
// decoders, which must let libjpeg and libpng clean up before refusing.
bool too_large(int64_t w, int64_t h) {
  return too_many_pixels(w, h) || w > kMaxImageSide || h > kMaxImageSide;
}

void refuse_huge(int64_t w, int64_t h, const std::string& label) {
  if (!too_large(w, h)) return;
  const std::string size = label + ": " + std::to_string(w) + "x" + std::to_string(h) + " pixels";
  if (too_many_pixels(w, h))
    throw InputError(size + " is more than the " + std::to_string(kMaxImagePixels) +
                     " the engine accepts (downscale it first)");
  throw InputError(size + " has a side longer than the " + std::to_string(kMaxImageSide) +
                   " the engine accepts");
}

// Whether OpenCV decodes the format from memory: JPEG, PNG, BMP, WebP, TIFF, PNM
// and PAM, JPEG 2000. For any other, cv::imdecode writes the bytes to a file of
// its own in /tmp, and leaves it there when the header's size fails its checks.
bool decodes_from_memory(const std::vector<uint8_t>& b) {
  return is_jpeg(b) || is_png(b) || starts_with(b, 0, "BM") || is_webp(b) || is_tiff(b) ||
         (b.size() >= 2 && b[0] == 'P' && b[1] >= '1' && b[1] <= '7') || is_jp2(b) || is_j2k(b);
}

// A JPEG decoded with libjpeg, as cv::imdecode(IMREAD_UNCHANGED) decodes it:
// the same library, and the same pixels for every file it accepts (grey as one
// channel, YCbCr and RGB as colour, CMYK and YCCK through OpenCV's CMYK to BGR),
// only with colour in RGB order, which saves a conversion. The error manager is
// the engine's own. OpenCV's prints libjpeg's warnings to stderr and returns the
// image: a file whose entropy-coded data is damaged came back with grey or
// garbled blocks and only a stray "Corrupt JPEG data" line. Here a warning
// refuses the file, with the first warning's words (the one OpenCV's printed),
// and a fatal error names libjpeg's reason. As in OpenCV, a fatal error after
// the last row (in markers after the image's data) does not undo the image.
struct JpegErrors {
  jpeg_error_mgr mgr;
  std::jmp_buf fatal;
  char warning[JMSG_LENGTH_MAX];  // the first warning, where `warned`
  char error[JMSG_LENGTH_MAX];    // the fatal error
  bool warned;
  bool all_rows;  // every row is decoded
};

void jpeg_fatal(j_common_ptr info) {
  auto* errors = reinterpret_cast<JpegErrors*>(info->err);
  info->err->format_message(info, errors->error);
  std::longjmp(errors->fatal, 1);
}

void jpeg_emit(j_common_ptr info, int level) {
  auto* errors = reinterpret_cast<JpegErrors*>(info->err);
  if (level >= 0 || errors->warned) return;  // trace messages; later warnings
  info->err->format_message(info, errors->warning);
  errors->warned = true;
}

// *img as a rows x cols image of `type` over *storage, resized for it: an
// 8-bit RGB image can then become the RgbImage's buffer without a copy.
void allocate_over(cv::Mat* img, std::vector<uint8_t>* storage, int rows, int cols, int type) {
  storage->resize(size_t(rows) * size_t(cols) * CV_ELEM_SIZE(type));
  *img = cv::Mat(rows, cols, type, storage->data());
}

enum class JpegRead { kFatal, kDecoded, kTooLarge };

// Decodes into *img, allocated by the caller's objects (nothing with a destructor
// is made here, where libjpeg may jump back to setjmp); kFatal with
// errors->error set on a fatal error, kTooLarge where the header declares more
// than the engine accepts. `cmyk` holds a CMYK row.
JpegRead jpeg_decode_into(const std::vector<uint8_t>& bytes, jpeg_decompress_struct* info, JpegErrors* errors,
                          cv::Mat* img, std::vector<uint8_t>* storage, std::vector<uint8_t>* cmyk) {
  if (setjmp(errors->fatal)) return errors->all_rows ? JpegRead::kDecoded : JpegRead::kFatal;
  jpeg_create_decompress(info);
  jpeg_mem_src(info, bytes.data(), static_cast<unsigned long>(bytes.size()));
  if (jpeg_read_header(info, TRUE) != JPEG_HEADER_OK) {
    std::snprintf(errors->error, sizeof errors->error, "it holds tables only, no image");
    return JpegRead::kFatal;
  }
  if (too_large(info->image_width, info->image_height)) return JpegRead::kTooLarge;
  const int components = info->num_components;
  if (components == 4) {
    info->out_color_space = JCS_CMYK;
  } else if (components > 1) {
    info->out_color_space = JCS_EXT_RGB;
  } else {
    info->out_color_space = JCS_GRAYSCALE;
  }
  jpeg_start_decompress(info);
  allocate_over(img, storage, static_cast<int>(info->output_height), static_cast<int>(info->output_width),
                components > 1 ? CV_8UC3 : CV_8UC1);
  if (components == 4) cmyk->resize(size_t(info->output_width) * 4);
  while (info->output_scanline < info->output_height) {
    uint8_t* row = img->ptr<uint8_t>(static_cast<int>(info->output_scanline));
    JSAMPROW into = components == 4 ? cmyk->data() : row;
    jpeg_read_scanlines(info, &into, 1);
    if (components == 4) {
      // OpenCV's CMYK to BGR, to its bit, in RGB order: each of C, M, Y as
      // k - (255 - v)·k / 256.
      const uint8_t* v = cmyk->data();
      for (uint32_t x = 0; x < info->output_width; ++x, v += 4, row += 3)
        for (int c = 0; c < 3; ++c) row[c] = uint8_t(v[3] - ((255 - v[c]) * v[3] >> 8));
    }
  }
  errors->all_rows = true;
  jpeg_finish_decompress(info);  // reads the markers up to EOI
  return JpegRead::kDecoded;
}

// The image, over *storage.
cv::Mat decode_jpeg(const std::vector<uint8_t>& bytes, const std::string& label,
                    std::vector<uint8_t>* storage) {
  jpeg_decompress_struct info{};
  JpegErrors errors{};
  info.err = jpeg_std_error(&errors.mgr);
  errors.mgr.error_exit = jpeg_fatal;
  errors.mgr.emit_message = jpeg_emit;
  cv::Mat img;
  std::vector<uint8_t> cmyk;
  const JpegRead read = jpeg_decode_into(bytes, &info, &errors, &img, storage, &cmyk);
  const int64_t width = info.image_width, height = info.image_height;
  jpeg_destroy_decompress(&info);
  if (read == JpegRead::kTooLarge) refuse_huge(width, height, label);
  if (errors.warned) throw InputError(label + ": corrupt JPEG data (libjpeg: " + errors.warning + ")");
  if (read == JpegRead::kFatal)
    throw InputError(label + ": a JPEG libjpeg cannot decode (" + errors.error + ")");
  return img;
}

// A PNG decoded with libpng, as cv::imdecode(IMREAD_UNCHANGED) decodes it: the
// same library and the same transforms (8 or 16 bits; one channel for grey,
// three for colour, four where there is alpha or, for colour, a tRNS chunk),
// only with colour in RGB order where OpenCV asks for BGR. The handlers are the
// engine's own. OpenCV's print libpng's warnings (benign, by libpng's rule: an
// sRGB profile it knows to be wrong, a bad CRC in an ancillary chunk) and errors
// to stderr, then return the image or nothing. Here warnings are not printed and
// an error names libpng's reason.
struct PngErrors {
  std::jmp_buf fatal;
  char error[256];
  png_uint_32 width, height;
};

struct PngSource {
  const uint8_t* data;
  size_t size, at;
};

void png_fatal(png_structp png, png_const_charp message) {
  auto* errors = static_cast<PngErrors*>(png_get_error_ptr(png));
  std::snprintf(errors->error, sizeof errors->error, "%s", message);
  std::longjmp(errors->fatal, 1);
}

void png_benign(png_structp, png_const_charp) {}

void png_read_bytes(png_structp png, png_bytep into, size_t n) {
  auto* source = static_cast<PngSource*>(png_get_io_ptr(png));
  if (n > source->size - source->at) png_error(png, "PNG input buffer is incomplete");  // OpenCV's words
  std::memcpy(into, source->data + source->at, n);
  source->at += n;
}

enum class PngRead { kFatal, kDecoded, kTooLarge };

// Decodes into *img and its row pointers *rows, both the caller's objects
// (nothing with a destructor is made here, where libpng may jump back to setjmp).
PngRead png_decode_into(png_structp png, png_infop info, PngErrors* errors, cv::Mat* img,
                        std::vector<uint8_t>* storage, std::vector<png_bytep>* rows) {
  if (setjmp(errors->fatal)) return PngRead::kFatal;
  png_read_info(png, info);
  int depth = 0, type = 0;
  png_get_IHDR(png, info, &errors->width, &errors->height, &depth, &type, nullptr, nullptr, nullptr);
  if (too_large(errors->width, errors->height)) return PngRead::kTooLarge;
  int channels = 1;
  if (type == PNG_COLOR_TYPE_RGB || type == PNG_COLOR_TYPE_PALETTE) {
    png_bytep trans = nullptr;
    int transparent = 0;
    png_color_16p trans_colour = nullptr;
    png_get_tRNS(png, info, &trans, &transparent, &trans_colour);
    channels = transparent > 0 ? 4 : 3;
  } else if (type == PNG_COLOR_TYPE_GRAY_ALPHA || type == PNG_COLOR_TYPE_RGB_ALPHA) {
    channels = 4;
  }
#if __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
  if (depth == 16) png_set_swap(png);  // PNG's samples are big-endian
#endif
  if (channels < 4)
    png_set_strip_alpha(png);
  else
    png_set_tRNS_to_alpha(png);
  if (type == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  if ((type & PNG_COLOR_MASK_COLOR) == 0 && depth < 8) png_set_expand_gray_1_2_4_to_8(png);
  if ((type & PNG_COLOR_MASK_COLOR) == 0 && channels > 1)  // colour stays in RGB order
    png_set_gray_to_rgb(png);
  else if (channels == 1)
    png_set_rgb_to_gray(png, 1, 0.299, 0.587);  // as OpenCV asks; grey stays grey
  png_set_interlace_handling(png);
  png_read_update_info(png, info);
  allocate_over(img, storage, static_cast<int>(errors->height), static_cast<int>(errors->width),
                CV_MAKETYPE(depth == 16 ? CV_16U : CV_8U, channels));
  rows->resize(errors->height);
  for (int y = 0; y < img->rows; ++y) (*rows)[size_t(y)] = img->ptr<uint8_t>(y);
  png_read_image(png, rows->data());
  png_read_end(png, nullptr);
  return PngRead::kDecoded;
}

// The image, over *storage.
cv::Mat decode_png(const std::vector<uint8_t>& bytes, const std::string& label,
                   std::vector<uint8_t>* storage) {
  PngErrors errors{};
  png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, &errors, png_fatal, png_benign);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!info) {
    png_destroy_read_struct(&png, nullptr, nullptr);
    throw Error(label + ": libpng cannot start (out of memory)");
  }
  PngSource source{bytes.data(), bytes.size(), 0};
  png_set_read_fn(png, &source, png_read_bytes);
  cv::Mat img;
  std::vector<png_bytep> rows;
  const PngRead read = png_decode_into(png, info, &errors, &img, storage, &rows);
  png_destroy_read_struct(&png, &info, nullptr);
  if (read == PngRead::kTooLarge) refuse_huge(errors.width, errors.height, label);
  if (read != PngRead::kDecoded)
    throw InputError(label + ": a PNG libpng cannot decode (" + errors.error + ")");
  return img;
}

// OpenCV's imgcodecs, loaded from the module libscalehp_imgcodecs.so on the first
// image that needs it (codecs/scalehp_imgcodecs.h): beside the engine's own file (the
// library, or the executable built with it), in its scalehp/ or ../lib/scalehp/ (an
// installed library or tool moved elsewhere), where it was installed, or, for an engine
// in the build tree, where it was built.
struct ImgCodecs {
  decltype(&scalehp_imgcodecs_decode) decode = nullptr;
  decltype(&scalehp_imgcodecs_read) read = nullptr;
};

const ImgCodecs& imgcodecs(const std::string& label) {
  static std::string why;  // why it did not load, for every image that needs it
  static const ImgCodecs* loaded = []() -> const ImgCodecs* {
    namespace fs = std::filesystem;
    const char* kName = "libscalehp_imgcodecs.so";
    std::vector<fs::path> paths;
    Dl_info self{};
    std::error_code ec;
    fs::path dir;  // the engine's own file's
    if (dladdr(reinterpret_cast<void*>(&imgcodecs), &self) && self.dli_fname && *self.dli_fname) {
      dir = fs::canonical(self.dli_fname, ec).parent_path();
      if (!ec) paths = {dir / kName, dir / "scalehp" / kName, dir / ".." / "lib" / "scalehp" / kName};
#ifdef SCALEHP_INSTALL_LIBDIR
      if (!ec) paths.push_back(dir / ".." / SCALEHP_INSTALL_LIBDIR / "scalehp" / kName);  // from bin/
#endif
    }
    const size_t beside = paths.size();
#ifdef SCALEHP_IMGCODECS_INSTALL_PATH
    paths.push_back(SCALEHP_IMGCODECS_INSTALL_PATH);
#endif
#ifdef SCALEHP_IMGCODECS_BUILD_PATH
    // Only for an engine that is itself in the build tree (the tests' binaries): an
    // installed library never loads code from where it was built.
    if (const fs::path tree = fs::canonical(SCALEHP_BUILD_DIR, ec); !ec && !dir.empty()) {
      const auto rel = dir.lexically_relative(tree);
      if (!rel.empty() && *rel.begin() != "..") paths.push_back(SCALEHP_IMGCODECS_BUILD_PATH);
    }
#endif
    for (const fs::path& p : paths) {
      if (!fs::exists(p, ec)) continue;
      void* h = dlopen(p.c_str(), RTLD_NOW | RTLD_LOCAL);
      if (!h) {
        const char* e = dlerror();
        why = e ? e : p.string() + " does not load";
        continue;
      }
      auto* m = new ImgCodecs;  // for the process's life, as the module is
      m->decode = reinterpret_cast<decltype(m->decode)>(dlsym(h, "scalehp_imgcodecs_decode"));
      m->read = reinterpret_cast<decltype(m->read)>(dlsym(h, "scalehp_imgcodecs_read"));
      if (m->decode && m->read) return m;
      why = p.string() + " lacks the module's functions";
      delete m;
      dlclose(h);
    }
    if (why.empty()) {
      why = "not found beside the engine";
      for (size_t i = beside; i < paths.size(); ++i)
        why += (i == beside ? ", nor at " : " or ") + paths[i].string();
    }
    return nullptr;
  }();
  if (!loaded)
    throw Error(label + ": this format is decoded by OpenCV's imgcodecs, through the module " +
                "libscalehp_imgcodecs.so (JPEG and PNG are decoded without it), which does not load: " + why);
  return *loaded;
}

// A copy of an image file's bytes for cv::imread, in a file with no name where the
// directory's file system allows (O_TMPFILE), read through /proc/self/fd: nothing is
// left behind even if the process is killed while OpenCV decodes. Elsewhere a named
// file from mkstemp, unlinked as soon as it is open where /proc lets it be read by
// its descriptor, and when the copy goes otherwise.
class TempCopy {
 public:
  TempCopy(const std::vector<uint8_t>& bytes, const std::string& label) {
    const char* tmpdir = std::getenv("TMPDIR");
    const std::string dir = tmpdir && *tmpdir ? tmpdir : "/tmp";
    const bool proc = ::access("/proc/self/fd", X_OK) == 0;
#ifdef O_TMPFILE
    if (proc) fd_ = ::open(dir.c_str(), O_TMPFILE | O_RDWR | O_CLOEXEC, 0600);
#endif
    if (fd_ < 0) {
      std::string name = dir + "/scalehp-image-XXXXXX";
      fd_ = mkostemp(name.data(), O_CLOEXEC);
      if (fd_ < 0) fail(errno, label, dir);
      if (proc)
        ::unlink(name.c_str());
      else
        name_ = name;
    }
    if (int err = 0; !write_to_fd(fd_, bytes.data(), bytes.size(), &err)) {
      release();
      fail(err, label, dir);
    }
    path_ = name_.empty() ? "/proc/self/fd/" + std::to_string(fd_) : name_;
  }
  ~TempCopy() { release(); }
  TempCopy(const TempCopy&) = delete;
  TempCopy& operator=(const TempCopy&) = delete;
  // Where cv::imread reads the copy.
  const std::string& path() const { return path_; }

 private:
  void release() {
    if (fd_ >= 0) ::close(fd_);
    if (!name_.empty()) ::unlink(name_.c_str());
    fd_ = -1;
    name_.clear();
  }
  [[noreturn]] static void fail(int err, const std::string& label, const std::string& dir) {
    throw Error(label + ": cannot write the temporary copy that OpenCV decodes this format from, in " + dir +
                " (set TMPDIR to a writable directory)" + system_reason(err));
  }
  int fd_ = -1;
  std::string name_;  // the named file, where it cannot be unlinked before decoding
  std::string path_;
};

// A file cut short (a partial download, a full disk) in the formats whose decoders
// would only print their complaint: its description, or empty. A PNG must hold its
// IEND chunk (anywhere: bytes appended after it are tolerated), and an uncompressed
// BMP and a binary PNM or PFM all their rows. Called after refuse_huge, so the sizes
// are small enough to multiply.
std::string cut_short(const std::vector<uint8_t>& b, int64_t w, int64_t h) {
  if (is_png(b)) {
    static const uint8_t kIend[8] = {'I', 'E', 'N', 'D', 0xae, 0x42, 0x60, 0x82};  // type and CRC
    // Searched from the end, where the chunk is: not a scan of every image's whole file.
    if (std::find_end(b.begin() + 8, b.end(), kIend, kIend + 8) == b.end())
      return "truncated PNG (no IEND chunk)";
    return "";
  }
  if (starts_with(b, 0, "BM") && b.size() >= 34 && le(b, 14, 4) >= 40) {
    const uint32_t compression = le(b, 30, 4);
    if (compression != 0 && compression != 3) return "";  // BI_RGB, BI_BITFIELDS: rows as they are
    const int64_t stride = (w * int64_t(le(b, 28, 2)) + 31) / 32 * 4;
    const int64_t need = int64_t(le(b, 10, 4)) + stride * h;
    if (int64_t(b.size()) < need)
      return "truncated BMP (its rows end at byte " + std::to_string(need) + ", the file at " +
             std::to_string(b.size()) + ")";
  }
  if (PnmHeader p; pnm_header(b, &p) && std::string("456Ff").find(p.kind) != std::string::npos) {  // binary
    const int64_t sample = p.kind == 'F' || p.kind == 'f' ? 4 : p.maxval > 255 ? 2 : 1;
    const int64_t row = p.kind == '4'                    ? (w + 7) / 8
                        : p.kind == '5' || p.kind == 'f' ? w * sample
                                                         : 3 * w * sample;
    const int64_t need = int64_t(p.pixels) + row * h;
    if (int64_t(b.size()) < need)
      return std::string("truncated ") + (sample == 4 ? "PFM" : "PNM") + " (its rows end at byte " +
             std::to_string(need) + ", the file at " + std::to_string(b.size()) + ")";
  }
  return "";
}

}  // namespace

RgbImage decode_image(const std::vector<uint8_t>& bytes, const std::string& label, DecodeNotes* notes) {
  if (bytes.empty()) throw InputError(label + ": the image file is empty");
  if (const char* video = video_format(bytes))
    throw InputError(label + ": " + video +
                     ", not an image (`scalehp infer` reads a video from its file, named with a video's "
                     "extension or none)");
  if (is_jpeg(bytes) && !jpeg_has_end_marker(bytes))
    throw InputError(label + ": truncated JPEG (no end-of-image marker)");
  // Read the size first so that a huge image is refused before it is decoded.
  int64_t pw = 0, ph = 0;
  if (peek_image_size(bytes, &pw, &ph)) {
    if (pw <= 0 || ph <= 0)
      throw InputError(label + ": its header declares a " + std::to_string(pw) + "x" + std::to_string(ph) +
                       " image, which has no pixels");
    refuse_huge(pw, ph, label);
    if (const std::string cut = cut_short(bytes, pw, ph); !cut.empty()) throw InputError(label + ": " + cut);
  }
  cv::Mat img;
  bool rgb_order = false;        // libjpeg and libpng give colour in RGB order, OpenCV in BGR
  std::vector<uint8_t> storage;  // libjpeg's and libpng's output
  char err[1024] = "";           // the module's reason, where OpenCV gives one
  try {
    if (is_jpeg(bytes)) {
      img = decode_jpeg(bytes, label, &storage);
      rgb_order = true;
    } else if (is_png(bytes)) {
      img = decode_png(bytes, label, &storage);
      rgb_order = true;
    } else {
      const ImgCodecs& codecs = imgcodecs(label);
      bool decoded;
      if (decodes_from_memory(bytes)) {
        decoded = codecs.decode(bytes.data(), bytes.size(), &img, err, sizeof err);
      } else {
        const TempCopy copy(bytes, label);
        decoded = codecs.read(copy.path().c_str(), &img, err, sizeof err);
      }
      if (!decoded) {
        // OpenCV's own limit, in a format whose size peek_image_size does not read.
        if (std::strstr(err, "CV_IO_MAX_IMAGE_PIXELS"))
          throw InputError(label +
                           ": its header declares more pixels than OpenCV decodes, far more than the " +
                           std::to_string(kMaxImagePixels) + " the engine accepts (downscale it first)");
        throw InputError(label + ": cannot decode the image (OpenCV: " + err + ")");
      }
    }
  } catch (const cv::Exception& e) {  // OpenCV's core, in the conversions of decode_jpeg/decode_png
    throw InputError(label + ": cannot decode the image (OpenCV: " + e.err + ")");
  }
  if (img.empty()) {
    if (const char* format = undecodable_format(bytes))
      throw InputError(label + ": " + format + ", which OpenCV cannot decode (convert it to JPEG or PNG)");
    throw InputError(label + ": not an image OpenCV can decode, or a corrupt/truncated one" +
                     (err[0] ? std::string(" (OpenCV: ") + err + ")" : ""));
  }
  refuse_huge(img.cols, img.rows, label);
  if (img.dims != 2 || img.cols < 1 || img.rows < 1) throw InputError(label + ": the image has no pixels");
  auto note = [&](const std::string& s) {
    if (notes) notes->conversions.push_back(s);
  };
  // Written out rather than cv::Mat::convertTo, so that tools/python's
  // preprocess.decode_rgb can do exactly the same: 16 bits to 8 by rounding
  // v / 257 (no ties: 257 is odd), floats by rounding 255·v (in float, ties to
  // even) clamped to [0, 255], NaN to 0.
  if (img.depth() == CV_16U) {
    img = to_8_bits<uint16_t>(img, [](uint16_t v) { return uint8_t((uint32_t(v) + 128) / 257); });
    note("16-bit samples scaled to 8 bits");
  } else if (img.depth() == CV_32F) {
    size_t nans = 0;  // said: a NaN is no colour, and 0 is a guess
    img = to_8_bits<float>(img, [&nans](float v) {
      v *= 255.0f;
      nans += std::isnan(v);
      return std::isnan(v) ? uint8_t(0) : uint8_t(std::nearbyint(std::clamp(v, 0.0f, 255.0f)));
    });
    note("floating-point samples scaled to 8 bits" +
         (nans ? "; " + std::to_string(nans) + " NaN sample" + (nans > 1 ? "s" : "") + " read as 0" : ""));
  } else if (img.depth() != CV_8U) {
    throw InputError(label + ": unsupported sample type (only 8-bit, 16-bit and float images)");
  }
  // As viewers show it, and as OpenCV decodes to 8-bit colour; IMREAD_UNCHANGED,
  // which keeps the depth and the alpha that the notes speak of, does not turn it.
  if (const int o = exif_orientation(bytes); o != 1) {
    apply_orientation(img, o);
    note(orientation_note(o));
  }
  if (img.channels() != 1 && img.channels() != 3 && img.channels() != 4)
    throw InputError(label + ": " + std::to_string(img.channels()) + "-channel images are not supported");
  RgbImage out;
  out.width = img.cols;
  out.height = img.rows;
  if (rgb_order && img.type() == CV_8UC3 && img.data == storage.data() && img.isContinuous()) {  // as decoded
    out.rgb = std::move(storage);
    return out;
  }
  // Converted straight into the returned buffer: cvtColor keeps a destination of
  // the right size and type.
  out.rgb.resize(size_t(out.width) * out.height * 3);
  cv::Mat rgb(img.rows, img.cols, CV_8UC3, out.rgb.data());
  switch (img.channels()) {
    case 1:
      cv::cvtColor(img, rgb, cv::COLOR_GRAY2RGB);
      note("grayscale replicated to RGB");
      break;
    case 3:
      if (rgb_order)
        img.copyTo(rgb);
      else
        cv::cvtColor(img, rgb, cv::COLOR_BGR2RGB);
      break;
    default:
      cv::cvtColor(img, rgb, rgb_order ? cv::COLOR_RGBA2RGB : cv::COLOR_BGRA2RGB);
      note("alpha channel dropped");
  }
  return out;
}

RgbImage load_image(const std::string& path, DecodeNotes* notes) {
  return decode_image(read_file_bytes(path, "image file"), path, notes);
}

void check_intrinsics(const Intrinsics<double>& K, int width, int height, const std::string& label) {
  auto bad = [&](const std::string& what) { throw InputError(label + ": " + what); };
  const std::string size = std::to_string(width) + "x" + std::to_string(height);
  if (!std::isfinite(K.fx) || !std::isfinite(K.fy) || !std::isfinite(K.cx) || !std::isfinite(K.cy))
    bad("intrinsics must be finite numbers");
  if (K.fx <= 0 || K.fy <= 0) bad("focal lengths fx, fy must be positive");
  // The view across the long edge, 2·atan(long / 2f), from 169° (f = 0.05 long edges) down to
  // 0.57° (f = 100 long edges): outside that the numbers are in other units or another
  // image's pixels, and the solve would place the hands absurdly far or near.
  const double long_edge = std::max(width, height);
  auto view_deg = [](double focal_per_long_edge) { return 2 * std::atan(0.5 / focal_per_long_edge) * 180 / M_PI; };
  for (const auto& [name, f] : {std::pair{"fx", K.fx}, std::pair{"fy", K.fy}})
    if (f < kMinFocalPerLongEdge * long_edge || f > kMaxFocalPerLongEdge * long_edge) {
      bad(std::string("focal length ") + name + " = " + format_general(f) + " px is absurd for a " + size +
          " image: it must lie between " + format_general(kMinFocalPerLongEdge) + " and " +
          format_general(kMaxFocalPerLongEdge) + " times the long edge (a field of view of " +
          format_fixed(view_deg(kMinFocalPerLongEdge), 0) + " to " +
          format_fixed(view_deg(kMaxFocalPerLongEdge), 2) + " degrees)");
    }
  if (K.fx > kMaxPixelAspect * K.fy || K.fy > kMaxPixelAspect * K.fx) {
    bad("pixel aspect fx/fy = " + format_general(K.fx / K.fy) + " is absurd (it must lie between 1/" +
        format_general(kMaxPixelAspect) + " and " + format_general(kMaxPixelAspect) + ")");
  }
  if (K.cx < -width || K.cx > 2.0 * width || K.cy < -height || K.cy > 2.0 * height) {
    bad("principal point (" + format_general(K.cx) + ", " + format_general(K.cy) + ") lies far outside the " +
        size + " image");
  }
}

void resized_size(int width, int height, int long_edge, int* out_width, int* out_height) {
  if (long_edge < 1 || long_edge > kMaxLongEdge)
    throw InputError("input long edge must lie between 1 and " + std::to_string(kMaxLongEdge) + ", got " +
                     std::to_string(long_edge));
  check_image_size(width, height, "image");
  const int long_side = std::max(width, height);
  const double r = double(long_edge) / long_side;
  const int w = width >= height ? long_edge : std::max(1, int(std::nearbyint(width * r)));
  const int h = height > width ? long_edge : std::max(1, int(std::nearbyint(height * r)));
  *out_width = w;
  *out_height = h;
}

void check_image_size(int width, int height, const std::string& label) {
  const std::string size = std::to_string(width) + "x" + std::to_string(height);
  if (width == 0 || height == 0) throw InputError(label + ": an empty image (" + size + ")");
  if (width < 0 || height < 0) throw InputError(label + ": image size " + size + " is negative");
  refuse_huge(width, height, label);
}

void check_image(const RgbImage& image, const std::string& label) {
  check_image_size(image.width, image.height, label);
  const std::string size = std::to_string(image.width) + "x" + std::to_string(image.height);
  const int64_t pixels = int64_t(image.width) * image.height;
  if (image.rgb.size() != size_t(pixels) * 3)
    throw InputError(label + ": a " + size + " RGB image needs " + std::to_string(pixels * 3) +
                     " bytes, its buffer holds " + std::to_string(image.rgb.size()));
}

NetworkInput preprocess(const RgbImage& image, int long_edge) {
  check_image(image, "image");
  NetworkInput out;
  resized_size(image.width, image.height, long_edge, &out.width, &out.height);
  out.scale_x = double(out.width) / image.width;
  out.scale_y = double(out.height) / image.height;
  // OpenCV's bilinear resize of the 8-bit image (half-pixel centres, fixed-point
  // weights, rounded back to 8 bits): exactly what the Python reference does, so
  // that both see the same network input bit for bit.
  const cv::Mat src(image.height, image.width, CV_8UC3, const_cast<uint8_t*>(image.rgb.data()));
  cv::Mat resized = src;
  if (out.width != image.width || out.height != image.height)
    cv::resize(src, resized, cv::Size(out.width, out.height), 0, 0, cv::INTER_LINEAR);
  const size_t plane = size_t(out.width) * out.height;
  out.chw.resize(3 * plane);
  for (int y = 0; y < out.height; ++y) {
    const uint8_t* row = resized.ptr<uint8_t>(y);
    for (int x = 0; x < out.width; ++x)
      for (int c = 0; c < 3; ++c)
        out.chw[c * plane + size_t(y) * out.width + x] = (float(row[x * 3 + c]) / 255.0f - kMean[c]) / kStd[c];
  }
  return out;
}

Intrinsics<double> resize_intrinsics(const Intrinsics<double>& K, double sx, double sy) {
  return {K.fx * sx, K.fy * sy, (K.cx + 0.5) * sx - 0.5, (K.cy + 0.5) * sy - 0.5};
}

void to_original_pixels(double sx, double sy, double* u, double* v) {
  *u = (*u + 0.5) / sx - 0.5;
  *v = (*v + 0.5) / sy - 0.5;
}

}  // namespace scalehp
