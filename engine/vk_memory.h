#pragma once
// Device memory: an Arena is one VkBuffer on one large allocation; tensors are
// BufferRanges inside it (weights arena, activation arena, input/staging
// arena). Offsets are aligned for storage and texel bindings alike. When the
// device's main memory is also host-visible (lavapipe, integrated GPUs, a
// discrete GPU with resizable BAR), arenas are mapped and uploads/readbacks
// are a memcpy (zero-copy); otherwise they go through a staging buffer.
#include <vulkan/vulkan.h>

#include <cstdint>
#include <string>
#include <vector>

namespace scalehp {

class Context;
class Arena;

// "143 MiB": bytes in MiB, rounded up, for messages; below a MiB "300 KiB" (rounded up), so
// that a small limit is not printed as "1 MiB".
std::string size_text(uint64_t bytes);

struct BufferRange {
  Arena* arena = nullptr;
  uint64_t offset = 0;
  uint64_t size = 0;
  bool valid() const { return arena != nullptr; }
  VkBuffer buffer() const;
  // Host pointer when the arena is mapped, else nullptr.
  void* mapped() const;
  bool overlaps(const BufferRange& o) const {
    return arena == o.arena && offset < o.offset + o.size && o.offset < offset + size;
  }
};

class Arena {
 public:
  // `host_access`: the host writes or reads it often (inputs, staging), so it
  // must be host-visible. Refuses sizes above maxMemoryAllocationSize.
  Arena(Context& ctx, uint64_t bytes, std::string name, bool host_access = false);
  ~Arena();
  Arena(const Arena&) = delete;
  Arena& operator=(const Arena&) = delete;

  const std::string& name() const { return name_; }
  uint64_t size() const { return size_; }
  uint64_t used() const { return used_; }
  VkBuffer buffer() const { return buffer_; }
  void* mapped() const { return mapped_; }
  Context& context() const { return ctx_; }

  // Next free range of `bytes` (rounded up to the context's alignment).
  // `what` names the tensor in the error when the arena is full.
  BufferRange allocate(uint64_t bytes, const std::string& what);
  // A range at a planned offset (the scheduler places activations itself).
  BufferRange at(uint64_t offset, uint64_t bytes);
  void reset() { used_ = 0; }

 private:
  Context& ctx_;
  std::string name_;
  uint64_t size_ = 0, used_ = 0;
  VkBuffer buffer_ = VK_NULL_HANDLE;
  VkDeviceMemory memory_ = VK_NULL_HANDLE;
  void* mapped_ = nullptr;
};

uint64_t align_up(uint64_t v, uint64_t a);

// The memory types an arena tries, best first, among those in `type_bits`:
// - zero-copy: device-local and host-visible on the device's largest
//   device-local heap (so not a discrete GPU's 256 MiB BAR window);
// - host_access (inputs, staging): host-visible system memory, then any
//   host-visible type (the BAR window);
//   otherwise: device-local on the largest heap, then any device-local;
// - then every other type. A type whose allocation fails for lack of memory
//   gives way to the next.
std::vector<uint32_t> arena_memory_types(const VkPhysicalDeviceMemoryProperties& memory, uint32_t type_bits,
                                         bool host_access);

// Records, after a transfer command that writes device memory, the barrier
// that makes those writes visible to later dispatches and copies. A fence wait
// and a later submit make host writes visible to the device, not device writes.
void transfer_write_barrier(VkCommandBuffer cb);

// Host <-> device copies; a memcpy on mapped arenas, a staging copy otherwise.
void upload(const BufferRange& dst, const void* src, uint64_t bytes);
void download(const BufferRange& src, void* dst, uint64_t bytes);
// Fills a range with a 32-bit pattern (e.g. 0x7fc00000, a quiet NaN) to catch
// kernels that leave outputs unwritten.
void fill_pattern(const BufferRange& dst, uint32_t pattern);

}  // namespace scalehp
