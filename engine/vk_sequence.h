#pragma once
// A Sequence is a recorded command buffer: many dispatches, a memory barrier
// only before a dispatch that touches a range an earlier dispatch wrote (or
// writes a range an earlier one read), a timestamp after every dispatch when
// asked, and any number of submits of the same recording.
//
//   Sequence seq(ctx, /*timestamps=*/true);
//   seq.dispatch(k, {a, b, out}, push, groups_x, groups_y, 1, "linear fc1");
//   seq.submit();            // ends recording, submits, waits
//   seq.submit();            // runs the same commands again
#include <vulkan/vulkan.h>

#include <cstdint>
#include <string>
#include <vector>

#include "vk_memory.h"

namespace scalehp {

class Context;
class Kernel;
struct Binding;

class Sequence {
 public:
  explicit Sequence(Context& ctx, bool timestamps = false);
  ~Sequence();
  Sequence(const Sequence&) = delete;
  Sequence& operator=(const Sequence&) = delete;

  // Records one dispatch; args[i] is bound to binding i of the kernel.
  void dispatch(const Kernel& kernel, const std::vector<BufferRange>& args, const void* push,
                uint32_t push_bytes, uint32_t gx, uint32_t gy = 1, uint32_t gz = 1,
                const std::string& label = "");
  template <class P>
  void dispatch(const Kernel& kernel, const std::vector<BufferRange>& args, const P& push, uint32_t gx,
                uint32_t gy = 1, uint32_t gz = 1, const std::string& label = "") {
    dispatch(kernel, args, &push, uint32_t(sizeof(P)), gx, gy, gz, label);
  }

  // Ends the recording (first call only), submits it and waits.
  void submit();
  bool ended() const { return ended_; }

  size_t dispatch_count() const { return labels_.size(); }
  size_t barrier_count() const { return barrier_before_.size(); }
  // Indices of the dispatches that are preceded by a barrier.
  const std::vector<size_t>& barrier_before() const { return barrier_before_; }
  const std::vector<std::string>& labels() const { return labels_; }
  bool timestamps() const { return timestamps_; }
  // Milliseconds of each dispatch in the last submit (timestamps on).
  std::vector<double> dispatch_ms() const;
  // Milliseconds from the start of the first dispatch to the end of the last.
  double gpu_ms() const;

 private:
  struct Access {
    VkBuffer buffer;
    uint64_t begin, end;
  };
  static bool overlaps(const std::vector<Access>& set, const Access& a);
  VkDescriptorSet allocate_set(VkDescriptorSetLayout layout, const std::vector<Binding>& bindings);
  void write_timestamp();

  Context& ctx_;
  bool timestamps_ = false;
  bool ended_ = false;
  VkCommandBuffer cb_ = VK_NULL_HANDLE;
  VkFence fence_ = VK_NULL_HANDLE;
  std::vector<VkDescriptorPool> pools_;
  // What the newest pool has left; a set that does not fit opens a new pool, so no allocation
  // is ever tried on a pool that lacks room (Vulkan 1.0 without maintenance1 forbids it).
  uint32_t sets_left_ = 0, storage_left_ = 0, texel_left_ = 0;
  std::vector<VkBufferView> views_;
  std::vector<VkQueryPool> queries_;  // chunks of kQueriesPerPool
  uint32_t query_count_ = 0;
  std::vector<Access> pending_reads_, pending_writes_;
  std::vector<size_t> barrier_before_;
  std::vector<std::string> labels_;
  std::vector<uint64_t> stamps_;
};

}  // namespace scalehp
