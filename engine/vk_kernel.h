#pragma once
// A Kernel is one compute pipeline: embedded SPIR-V (shaders/<shader>.comp),
// the kind of each binding, a push-constant block and specialization
// constants (workgroup and tile sizes). Kernels are created through
// Context::kernel(desc), which caches them by description.
//
// Shader conventions (see docs/ENGINE.md): set 0, bindings 0..n-1 in the order
// of KernelDesc::bindings; specialization constant ids 0..k-1 in the order of
// KernelDesc::spec (by convention id 0 is local_size_x); one push-constant
// block at offset 0.
#include <vulkan/vulkan.h>

#include <cstdint>
#include <string>
#include <vector>

namespace scalehp {

class Context;

enum class Access { Read, Write, ReadWrite };

struct Binding {
  VkDescriptorType type = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
  VkFormat texel_format = VK_FORMAT_UNDEFINED;  // uniform texel buffers only
  Access access = Access::Read;

  // `buffer` of any type, read or written by the shader.
  static Binding storage_in() {
    return {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, VK_FORMAT_UNDEFINED, Access::Read};
  }
  static Binding storage_out() {
    return {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, VK_FORMAT_UNDEFINED, Access::Write};
  }
  static Binding storage_inout() {
    return {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, VK_FORMAT_UNDEFINED, Access::ReadWrite};
  }
  // `uniform samplerBuffer` read with texelFetch; about 2x faster than
  // storage-buffer reads on lavapipe. vec4 texels need a range that is a
  // multiple of 16 bytes (tensors are allocated that way).
  static Binding texel_vec4() {
    return {VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, VK_FORMAT_R32G32B32A32_SFLOAT, Access::Read};
  }
  static Binding texel_float() {
    return {VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, VK_FORMAT_R32_SFLOAT, Access::Read};
  }
  static Binding texel_int() {
    return {VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, VK_FORMAT_R32_SINT, Access::Read};
  }
  bool writes() const { return access != Access::Read; }
  bool reads() const { return access != Access::Write; }
};

struct KernelDesc {
  std::string shader;             // file stem in shaders/
  std::vector<Binding> bindings;  // set 0, binding i
  uint32_t push_size = 0;         // bytes of the push-constant block
  std::vector<uint32_t> spec;     // constant_id i = spec[i] (int, uint or float bits)
  // Ask for a workgroup of exactly one full subgroup of `spec[0]` lanes where
  // the device supports subgroup size control (needed by shaders whose
  // reductions assume gl_NumSubgroups == 1).
  bool one_subgroup = false;
  std::string key() const;
};

class Kernel {
 public:
  Kernel(Context& ctx, const KernelDesc& desc);
  ~Kernel();
  Kernel(const Kernel&) = delete;
  Kernel& operator=(const Kernel&) = delete;

  const KernelDesc& desc() const { return desc_; }
  VkPipeline pipeline() const { return pipeline_; }
  VkPipelineLayout layout() const { return layout_; }
  VkDescriptorSetLayout set_layout() const { return set_layout_; }

 private:
  Context& ctx_;
  KernelDesc desc_;
  VkDescriptorSetLayout set_layout_ = VK_NULL_HANDLE;
  VkPipelineLayout layout_ = VK_NULL_HANDLE;
  VkPipeline pipeline_ = VK_NULL_HANDLE;
};

// Float bits for a specialization constant declared `const float`.
uint32_t spec_float(float f);

}  // namespace scalehp
