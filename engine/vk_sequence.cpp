#include "vk_sequence.h"

#include <algorithm>

#include "error.h"
#include "vk_context.h"
#include "vk_kernel.h"

namespace scalehp {

static constexpr uint32_t kQueriesPerPool = 256;
static constexpr uint32_t kSetsPerPool = 64;
static constexpr uint32_t kDescriptorsPerPool = kSetsPerPool * 8;  // of each type

Sequence::Sequence(Context& ctx, bool timestamps)
    : ctx_(ctx), timestamps_(timestamps && ctx.info().timestamps) {
  VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
  ai.commandPool = ctx.command_pool();
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  vk_check(vkAllocateCommandBuffers(ctx.device(), &ai, &cb_), "vkAllocateCommandBuffers");
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  vk_check(vkBeginCommandBuffer(cb_, &bi), "vkBeginCommandBuffer");
  VkFenceCreateInfo fci{VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
  vk_check(vkCreateFence(ctx.device(), &fci, nullptr, &fence_), "vkCreateFence");
  if (timestamps_) write_timestamp();
}

Sequence::~Sequence() {
  VkDevice dev = ctx_.device();
  vkFreeCommandBuffers(dev, ctx_.command_pool(), 1, &cb_);
  vkDestroyFence(dev, fence_, nullptr);
  for (auto v : views_) vkDestroyBufferView(dev, v, nullptr);
  for (auto p : pools_) vkDestroyDescriptorPool(dev, p, nullptr);
  for (auto q : queries_) vkDestroyQueryPool(dev, q, nullptr);
}

void Sequence::write_timestamp() {
  if (query_count_ % kQueriesPerPool == 0) {
    VkQueryPoolCreateInfo qci{VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO};
    qci.queryType = VK_QUERY_TYPE_TIMESTAMP;
    qci.queryCount = kQueriesPerPool;
    VkQueryPool pool;
    vk_check(vkCreateQueryPool(ctx_.device(), &qci, nullptr, &pool), "vkCreateQueryPool");
    queries_.push_back(pool);
    vkCmdResetQueryPool(cb_, pool, 0, kQueriesPerPool);  // on every submit of this recording
  }
  vkCmdWriteTimestamp(cb_, VK_PIPELINE_STAGE_BOTTOM_OF_PIPE_BIT, queries_.back(),
                      query_count_ % kQueriesPerPool);
  ++query_count_;
}

VkDescriptorSet Sequence::allocate_set(VkDescriptorSetLayout layout, const std::vector<Binding>& bindings) {
  uint32_t storage = 0, texel = 0;
  for (const Binding& b : bindings) ++(b.type == VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER ? texel : storage);
  if (storage > kDescriptorsPerPool || texel > kDescriptorsPerPool)
    throw Error("a kernel with " + std::to_string(bindings.size()) +
                " bindings needs more descriptors of one type than a pool holds (" +
                std::to_string(kDescriptorsPerPool) + ")");
  if (sets_left_ == 0 || storage > storage_left_ || texel > texel_left_) {
    VkDescriptorPoolSize sizes[] = {{VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, kDescriptorsPerPool},
                                    {VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, kDescriptorsPerPool}};
    VkDescriptorPoolCreateInfo pci{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
    pci.maxSets = kSetsPerPool;
    pci.poolSizeCount = 2;
    pci.pPoolSizes = sizes;
    VkDescriptorPool pool;
    vk_check(vkCreateDescriptorPool(ctx_.device(), &pci, nullptr, &pool), "vkCreateDescriptorPool");
    pools_.push_back(pool);
    sets_left_ = kSetsPerPool;
    storage_left_ = texel_left_ = kDescriptorsPerPool;
  }
  VkDescriptorSetAllocateInfo ai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
  ai.descriptorPool = pools_.back();
  ai.descriptorSetCount = 1;
  ai.pSetLayouts = &layout;
  VkDescriptorSet set = VK_NULL_HANDLE;
  vk_check(vkAllocateDescriptorSets(ctx_.device(), &ai, &set), "vkAllocateDescriptorSets");
  --sets_left_;
  storage_left_ -= storage;
  texel_left_ -= texel;
  return set;
}

bool Sequence::overlaps(const std::vector<Access>& set, const Access& a) {
  for (const Access& s : set)
    if (s.buffer == a.buffer && s.begin < a.end && a.begin < s.end) return true;
  return false;
}

static uint32_t texel_size(VkFormat f) { return f == VK_FORMAT_R32G32B32A32_SFLOAT ? 16 : 4; }

void Sequence::dispatch(const Kernel& kernel, const std::vector<BufferRange>& args, const void* push,
                        uint32_t push_bytes, uint32_t gx, uint32_t gy, uint32_t gz,
                        const std::string& label) {
  if (ended_) throw Error("Sequence: dispatch after submit (record a new Sequence)");
  const KernelDesc& kd = kernel.desc();
  const std::string who = "kernel " + kd.shader + (label.empty() ? "" : " (" + label + ")");
  if (args.size() != kd.bindings.size())
    throw Error(who + ": " + std::to_string(args.size()) + " buffers for " +
                std::to_string(kd.bindings.size()) + " bindings");
  if (push_bytes != kd.push_size)
    throw Error(who + ": push constants of " + std::to_string(push_bytes) + " bytes, the kernel declares " +
                std::to_string(kd.push_size));
  const DeviceInfo& info = ctx_.info();
  const uint32_t groups[3] = {gx, gy, gz};
  for (int d = 0; d < 3; ++d)
    if (groups[d] > info.max_workgroup_count[d])
      throw InputError(who + ": " + std::to_string(groups[d]) + " workgroups along axis " +
                       std::to_string(d) + " exceed the device's maxComputeWorkGroupCount (" +
                       std::to_string(info.max_workgroup_count[d]) + ")" + kTooLargeForTheDevice);
  if (gx == 0 || gy == 0 || gz == 0) return;  // nothing to do: record nothing

  VkDescriptorSet set = allocate_set(kernel.set_layout(), kd.bindings);
  std::vector<VkDescriptorBufferInfo> infos(args.size());
  std::vector<VkBufferView> views(args.size(), VK_NULL_HANDLE);
  std::vector<VkWriteDescriptorSet> writes(args.size());
  std::vector<Access> reads, written;
  for (size_t i = 0; i < args.size(); ++i) {
    const BufferRange& a = args[i];
    const Binding& b = kd.bindings[i];
    if (!a.valid()) throw Error(who + ": binding " + std::to_string(i) + " has no buffer");
    uint64_t range = std::max<uint64_t>(a.size, 4);
    VkWriteDescriptorSet& w = writes[i];
    w = VkWriteDescriptorSet{VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
    w.dstSet = set;
    w.dstBinding = uint32_t(i);
    w.descriptorCount = 1;
    w.descriptorType = b.type;
    if (b.type == VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER) {
      range = align_up(range, texel_size(b.texel_format));
      if (a.offset + range > a.arena->size()) range -= texel_size(b.texel_format);
      if (range / texel_size(b.texel_format) > info.max_texel_buffer_elements)
        throw InputError(who + ": binding " + std::to_string(i) + " reads " + std::to_string(range) +
                         " bytes as texels, more than the device's maxTexelBufferElements (" +
                         std::to_string(info.max_texel_buffer_elements) + ")" + kTooLargeForTheDevice);
      VkBufferViewCreateInfo vci{VK_STRUCTURE_TYPE_BUFFER_VIEW_CREATE_INFO};
      vci.buffer = a.buffer();
      vci.format = b.texel_format;
      vci.offset = a.offset;
      vci.range = range;
      vk_check(vkCreateBufferView(ctx_.device(), &vci, nullptr, &views[i]), "vkCreateBufferView");
      views_.push_back(views[i]);
      w.pTexelBufferView = &views[i];
    } else {
      // An output's binding covers its allocation's padding to 16 bytes, which a kernel's last
      // vec4 store writes (every allocation is rounded up to 16, every offset aligned to 16):
      // past the bound range that store is undefined, and a device with robustBufferAccess
      // may drop all of it, the tensor's last elements with the padding.
      if (const uint64_t padded = std::min(align_up(range, 16), a.arena->size() - a.offset);
          b.writes() && padded <= info.max_storage_buffer_range)
        range = std::max(range, padded);
      if (range > info.max_storage_buffer_range)
        throw InputError(who + ": binding " + std::to_string(i) + " is " + size_text(range) +
                         ", more than the device's maxStorageBufferRange (" +
                         size_text(info.max_storage_buffer_range) + ")" + kTooLargeForTheDevice);
      infos[i] = {a.buffer(), a.offset, range};
      w.pBufferInfo = &infos[i];
    }
    Access acc{a.buffer(), a.offset, a.offset + range};
    if (b.reads()) reads.push_back(acc);
    if (b.writes()) written.push_back(acc);
  }
  vkUpdateDescriptorSets(ctx_.device(), uint32_t(writes.size()), writes.data(), 0, nullptr);

  bool hazard = false;
  for (const Access& r : reads) hazard = hazard || overlaps(pending_writes_, r);
  for (const Access& w : written)
    hazard = hazard || overlaps(pending_writes_, w) || overlaps(pending_reads_, w);
  if (hazard) {
    VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
    mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT;
    mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT;
    vkCmdPipelineBarrier(cb_, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT, 0,
                         1, &mb, 0, nullptr, 0, nullptr);
    barrier_before_.push_back(labels_.size());
    pending_reads_.clear();
    pending_writes_.clear();
  }
  pending_reads_.insert(pending_reads_.end(), reads.begin(), reads.end());
  pending_writes_.insert(pending_writes_.end(), written.begin(), written.end());

  vkCmdBindPipeline(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, kernel.pipeline());
  vkCmdBindDescriptorSets(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, kernel.layout(), 0, 1, &set, 0, nullptr);
  if (push_bytes) vkCmdPushConstants(cb_, kernel.layout(), VK_SHADER_STAGE_COMPUTE_BIT, 0, push_bytes, push);
  vkCmdDispatch(cb_, gx, gy, gz);
  labels_.push_back(label.empty() ? kd.shader : label);
  if (timestamps_) write_timestamp();
}

void Sequence::submit() {
  if (!ended_) {
    // Make shader writes visible to the host (mapped arenas) and to whatever is
    // submitted after this: copies and fills (readbacks, the next run's poison)
    // and the dispatches of the next stage's Sequence, which read this one's
    // outputs on the device. A fence wait in between makes them visible to the
    // host only, not to later device commands; a barrier's second scope
    // reaches into later submissions.
    VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
    mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT;
    mb.dstAccessMask = VK_ACCESS_HOST_READ_BIT | VK_ACCESS_TRANSFER_READ_BIT | VK_ACCESS_TRANSFER_WRITE_BIT |
                       VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT;
    vkCmdPipelineBarrier(
        cb_, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT,
        VK_PIPELINE_STAGE_HOST_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT | VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT, 0,
        1, &mb, 0, nullptr, 0, nullptr);
    vk_check(vkEndCommandBuffer(cb_), "vkEndCommandBuffer");
    ended_ = true;
  }
  vk_check(vkResetFences(ctx_.device(), 1, &fence_), "vkResetFences");
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &cb_;
  vk_check(vkQueueSubmit(ctx_.queue(), 1, &si, fence_), "vkQueueSubmit");
  vk_check(vkWaitForFences(ctx_.device(), 1, &fence_, VK_TRUE, UINT64_MAX), "vkWaitForFences");
  if (timestamps_) {
    stamps_.assign(query_count_, 0);
    for (uint32_t p = 0; p < queries_.size(); ++p) {
      uint32_t n = std::min(kQueriesPerPool, query_count_ - p * kQueriesPerPool);
      vk_check(
          vkGetQueryPoolResults(ctx_.device(), queries_[p], 0, n, n * 8, stamps_.data() + p * kQueriesPerPool,
                                8, VK_QUERY_RESULT_64_BIT | VK_QUERY_RESULT_WAIT_BIT),
          "vkGetQueryPoolResults");
    }
  }
}

std::vector<double> Sequence::dispatch_ms() const {
  std::vector<double> ms;
  if (stamps_.size() < 2) return ms;
  double period = ctx_.info().timestamp_period_ns * 1e-6;
  for (size_t i = 1; i < stamps_.size(); ++i) ms.push_back(double(stamps_[i] - stamps_[i - 1]) * period);
  return ms;
}

double Sequence::gpu_ms() const {
  if (stamps_.size() < 2) return 0;
  return double(stamps_.back() - stamps_.front()) * ctx_.info().timestamp_period_ns * 1e-6;
}

}  // namespace scalehp
