#pragma once
// Token counts at which `scalehp bench ops` times the ops (OpDef::bench).
// Encoder tokens are the four feature levels at strides 8, 16, 32, 64:
// a 1280x960 image gives 160x120 + 80x60 + 40x30 + 20x15 = 25500 tokens,
// the small default model's 640x480 input 80x60 + 40x30 + 20x15 + 10x8 = 6380.
#include <cstdint>

namespace scalehp::bench {

constexpr int64_t kTokens1280 = 25500;
constexpr int64_t kTokensSmall = 6380;
constexpr int64_t kQueries = 900;
constexpr int64_t kHands = 4;                 // K kept hands
constexpr int64_t kHandTokens = 43 * kHands;  // 1 scale + 21 2D + 21 3D tokens per hand
constexpr int64_t kDim = 256, kFfn = 2048, kHeads = 8, kLevels = 4, kPoints = 4;

}  // namespace scalehp::bench
