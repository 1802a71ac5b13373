#include "vk_kernel.h"

#include <cstring>

#include "error.h"
#include "spirv_registry.h"
#include "vk_context.h"

namespace scalehp {

uint32_t spec_float(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return u;
}

std::string KernelDesc::key() const {
  std::string k = shader + "|";
  for (const Binding& b : bindings)
    k += std::to_string(int(b.type)) + ":" + std::to_string(int(b.texel_format)) + ",";
  k += "|" + std::to_string(push_size) + "|";
  for (uint32_t s : spec) k += std::to_string(s) + ",";
  return k + (one_subgroup ? "|1" : "|0");
}

Kernel::Kernel(Context& ctx, const KernelDesc& desc) : ctx_(ctx), desc_(desc) {
  const SpirvBlob* spv = find_spirv(desc.shader.c_str());
  if (!spv) throw Error("no embedded shader named '" + desc.shader + "' (shaders/" + desc.shader + ".comp)");
  if (desc.push_size > ctx.info().max_push_constants)
    throw Error("kernel " + desc.shader + ": push constants of " + std::to_string(desc.push_size) +
                " bytes exceed the device's " + std::to_string(ctx.info().max_push_constants));
  VkDevice dev = ctx.device();

  std::vector<VkDescriptorSetLayoutBinding> lb(desc.bindings.size());
  for (size_t i = 0; i < lb.size(); ++i) {
    lb[i].binding = uint32_t(i);
    lb[i].descriptorType = desc.bindings[i].type;
    lb[i].descriptorCount = 1;
    lb[i].stageFlags = VK_SHADER_STAGE_COMPUTE_BIT;
  }
  VkDescriptorSetLayoutCreateInfo dci{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  dci.bindingCount = uint32_t(lb.size());
  dci.pBindings = lb.data();
  vk_check(vkCreateDescriptorSetLayout(dev, &dci, nullptr, &set_layout_), "vkCreateDescriptorSetLayout");

  VkPushConstantRange pcr{VK_SHADER_STAGE_COMPUTE_BIT, 0, desc.push_size};
  VkPipelineLayoutCreateInfo pli{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  pli.setLayoutCount = 1;
  pli.pSetLayouts = &set_layout_;
  pli.pushConstantRangeCount = desc.push_size ? 1 : 0;
  pli.pPushConstantRanges = &pcr;
  vk_check(vkCreatePipelineLayout(dev, &pli, nullptr, &layout_), "vkCreatePipelineLayout");

  VkShaderModuleCreateInfo smi{VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO};
  smi.codeSize = spv->count * 4;
  smi.pCode = spv->words;
  VkShaderModule module;
  vk_check(vkCreateShaderModule(dev, &smi, nullptr, &module), "vkCreateShaderModule");

  std::vector<VkSpecializationMapEntry> entries(desc.spec.size());
  for (size_t i = 0; i < entries.size(); ++i) entries[i] = {uint32_t(i), uint32_t(4 * i), 4};
  VkSpecializationInfo si{uint32_t(entries.size()), entries.data(), desc.spec.size() * 4, desc.spec.data()};

  VkPipelineShaderStageRequiredSubgroupSizeCreateInfo rss{
      VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_REQUIRED_SUBGROUP_SIZE_CREATE_INFO};
  VkComputePipelineCreateInfo cpi{VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO};
  cpi.stage.sType = VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO;
  cpi.stage.stage = VK_SHADER_STAGE_COMPUTE_BIT;
  cpi.stage.module = module;
  cpi.stage.pName = "main";
  cpi.stage.pSpecializationInfo = entries.empty() ? nullptr : &si;
  if (desc.one_subgroup && ctx.info().subgroup_size_control && !desc.spec.empty()) {
    rss.requiredSubgroupSize = desc.spec[0];
    cpi.stage.pNext = &rss;
    cpi.stage.flags = VK_PIPELINE_SHADER_STAGE_CREATE_REQUIRE_FULL_SUBGROUPS_BIT;
  }
  cpi.layout = layout_;
  VkResult r = vkCreateComputePipelines(dev, ctx.pipeline_cache(), 1, &cpi, nullptr, &pipeline_);
  vkDestroyShaderModule(dev, module, nullptr);
  if (r != VK_SUCCESS) {
    vkDestroyPipelineLayout(dev, layout_, nullptr);
    vkDestroyDescriptorSetLayout(dev, set_layout_, nullptr);
    vk_check(r, ("vkCreateComputePipelines(" + desc.shader + ")").c_str());
  }
}

Kernel::~Kernel() {
  VkDevice dev = ctx_.device();
  vkDestroyPipeline(dev, pipeline_, nullptr);
  vkDestroyPipelineLayout(dev, layout_, nullptr);
  vkDestroyDescriptorSetLayout(dev, set_layout_, nullptr);
}

}  // namespace scalehp
