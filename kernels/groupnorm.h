#pragma once
// groupnorm: GroupNorm of one image x[C,H,W]: the C channels are split into
// `groups` consecutive groups; each group is normalized by its mean and biased
// variance over (C/groups)·H·W values, then scaled per channel.
#include "eigen_types.h"

namespace scalehp {

// x: [C, H·W]; gamma, beta: [C]. Throws InputError when C % groups != 0.
RowMatrix groupnorm_reference(const RowMatrix& x, const Vector& gamma, const Vector& beta, int groups,
                              float eps);

}  // namespace scalehp
