#include "vk_memory.h"

#include <algorithm>
#include <cstring>
#include <memory>
#include <vector>

#include "error.h"
#include "vk_context.h"

namespace scalehp {

uint64_t align_up(uint64_t v, uint64_t a) { return (v + a - 1) / a * a; }

VkBuffer BufferRange::buffer() const { return arena ? arena->buffer() : VK_NULL_HANDLE; }
void* BufferRange::mapped() const {
  return arena && arena->mapped() ? static_cast<char*>(arena->mapped()) + offset : nullptr;
}

static std::string mib(uint64_t b) { return std::to_string((b + (1 << 20) - 1) >> 20) + " MiB"; }

std::string size_text(uint64_t bytes) {
  return bytes >= (uint64_t(1) << 20) ? mib(bytes) : std::to_string((bytes + 1023) / 1024) + " KiB";
}

Arena::Arena(Context& ctx, uint64_t bytes, std::string name, bool host_access)
    : ctx_(ctx), name_(std::move(name)) {
  size_ = align_up(std::max<uint64_t>(bytes, 16), ctx.alignment());
  const DeviceInfo& info = ctx.info();
  if (info.max_memory_allocation && size_ > info.max_memory_allocation)
    throw InputError("arena '" + name_ + "' needs " + mib(size_) + " in one allocation; " + info.name +
                     " allows at most " + mib(info.max_memory_allocation) + " (maxMemoryAllocationSize)" +
                     kTooLargeForTheDevice);
  VkBufferCreateInfo bci{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
  bci.size = size_;
  bci.usage = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_UNIFORM_TEXEL_BUFFER_BIT |
              VK_BUFFER_USAGE_STORAGE_TEXEL_BUFFER_BIT | VK_BUFFER_USAGE_TRANSFER_SRC_BIT |
              VK_BUFFER_USAGE_TRANSFER_DST_BIT;
  bci.sharingMode = VK_SHARING_MODE_EXCLUSIVE;
  VkDevice dev = ctx.device();
  vk_check(vkCreateBuffer(dev, &bci, nullptr, &buffer_), "vkCreateBuffer");
  VkMemoryRequirements req;
  vkGetBufferMemoryRequirements(dev, buffer_, &req);
  const std::vector<uint32_t> types =
      arena_memory_types(ctx.memory_properties(), req.memoryTypeBits, host_access);
  if (types.empty()) {
    vkDestroyBuffer(dev, buffer_, nullptr);
    throw Error("arena '" + name_ + "': no memory type fits the buffer");
  }
  VkResult r = VK_ERROR_OUT_OF_DEVICE_MEMORY;
  uint32_t type = types[0];
  for (uint32_t t : types) {
    VkMemoryAllocateInfo mai{VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO};
    mai.allocationSize = req.size;
    mai.memoryTypeIndex = t;
    r = vkAllocateMemory(dev, &mai, nullptr, &memory_);
    type = t;
    if (r != VK_ERROR_OUT_OF_DEVICE_MEMORY && r != VK_ERROR_OUT_OF_HOST_MEMORY) break;
  }
  if (r != VK_SUCCESS) {
    vkDestroyBuffer(dev, buffer_, nullptr);
    throw Error("arena '" + name_ + "': allocating " + mib(req.size) + " of device memory failed (VkResult " +
                std::to_string(int(r)) +
                (types.size() > 1 ? ", in each of " + std::to_string(types.size()) + " memory types"
                                  : std::string()) +
                ")");
  }
  vk_check(vkBindBufferMemory(dev, buffer_, memory_, 0), "vkBindBufferMemory");
  const VkMemoryPropertyFlags host =
      VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
  const VkMemoryPropertyFlags flags = ctx.memory_properties().memoryTypes[type].propertyFlags;
  if ((flags & host) == host && (host_access || !ctx.force_staging()))
    vk_check(vkMapMemory(dev, memory_, 0, VK_WHOLE_SIZE, 0, &mapped_), "vkMapMemory");
}

std::vector<uint32_t> arena_memory_types(const VkPhysicalDeviceMemoryProperties& memory, uint32_t type_bits,
                                         bool host_access) {
  const VkMemoryPropertyFlags local = VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT;
  const VkMemoryPropertyFlags host =
      VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
  int main_heap = -1;
  for (uint32_t h = 0; h < memory.memoryHeapCount; ++h)
    if ((memory.memoryHeaps[h].flags & VK_MEMORY_HEAP_DEVICE_LOCAL_BIT) &&
        (main_heap < 0 || memory.memoryHeaps[h].size > memory.memoryHeaps[main_heap].size))
      main_heap = int(h);
  std::vector<uint32_t> order;
  auto add = [&](auto&& wanted) {
    for (uint32_t t = 0; t < memory.memoryTypeCount; ++t) {
      const VkMemoryType& m = memory.memoryTypes[t];
      if (!(type_bits & (1u << t)) || !wanted(m.propertyFlags, int(m.heapIndex))) continue;
      if (std::find(order.begin(), order.end(), t) == order.end()) order.push_back(t);
    }
  };
  auto has = [](VkMemoryPropertyFlags f, VkMemoryPropertyFlags want) { return (f & want) == want; };
  add([&](VkMemoryPropertyFlags f, int heap) { return has(f, local | host) && heap == main_heap; });
  if (host_access) {
    add([&](VkMemoryPropertyFlags f, int) { return has(f, host) && !(f & local); });
    add([&](VkMemoryPropertyFlags f, int) { return has(f, host); });
  } else {
    add([&](VkMemoryPropertyFlags f, int heap) { return has(f, local) && heap == main_heap; });
    add([&](VkMemoryPropertyFlags f, int) { return has(f, local); });
  }
  add([](VkMemoryPropertyFlags, int) { return true; });
  return order;
}

Arena::~Arena() {
  VkDevice dev = ctx_.device();
  if (mapped_) vkUnmapMemory(dev, memory_);
  vkDestroyBuffer(dev, buffer_, nullptr);
  vkFreeMemory(dev, memory_, nullptr);
}

BufferRange Arena::allocate(uint64_t bytes, const std::string& what) {
  uint64_t need = align_up(std::max<uint64_t>(bytes, 16), ctx_.alignment());
  if (used_ + need > size_)
    throw Error("arena '" + name_ + "' is full: " + what + " needs " + std::to_string(need) + " bytes, " +
                std::to_string(size_ - used_) + " of " + std::to_string(size_) + " are left");
  BufferRange r{this, used_, bytes};
  used_ += need;
  return r;
}

BufferRange Arena::at(uint64_t offset, uint64_t bytes) {
  if (offset % ctx_.alignment() || offset + bytes > size_)
    throw Error("arena '" + name_ + "': range at " + std::to_string(offset) + " of " + std::to_string(bytes) +
                " bytes is misaligned or outside the arena");
  return BufferRange{this, offset, bytes};
}

void transfer_write_barrier(VkCommandBuffer cb) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_READ_BIT |
                     VK_ACCESS_TRANSFER_WRITE_BIT;
  vkCmdPipelineBarrier(cb, VK_PIPELINE_STAGE_TRANSFER_BIT,
                       VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT, 0, 1, &mb, 0,
                       nullptr, 0, nullptr);
}

static void staged_copy(const BufferRange& r, void* host, uint64_t bytes, bool to_device) {
  Context& ctx = r.arena->context();
  Arena& staging = ctx.staging(bytes);
  if (!staging.mapped()) throw Error("no host-visible memory for a staging buffer");
  if (to_device) std::memcpy(staging.mapped(), host, bytes);
  VkBufferCopy region{to_device ? 0 : r.offset, to_device ? r.offset : 0, bytes};
  ctx.run_once([&](VkCommandBuffer cb) {
    if (to_device) {
      vkCmdCopyBuffer(cb, staging.buffer(), r.buffer(), 1, &region);
      transfer_write_barrier(cb);
    } else {
      vkCmdCopyBuffer(cb, r.buffer(), staging.buffer(), 1, &region);
      VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};  // the staging bytes, to the host
      mb.srcAccessMask = VK_ACCESS_TRANSFER_WRITE_BIT;
      mb.dstAccessMask = VK_ACCESS_HOST_READ_BIT;
      vkCmdPipelineBarrier(cb, VK_PIPELINE_STAGE_TRANSFER_BIT, VK_PIPELINE_STAGE_HOST_BIT, 0, 1, &mb, 0,
                           nullptr, 0, nullptr);
    }
  });
  if (!to_device) std::memcpy(host, staging.mapped(), bytes);
}

void upload(const BufferRange& dst, const void* src, uint64_t bytes) {
  if (bytes > dst.size) throw Error("upload of " + std::to_string(bytes) + " bytes into a smaller range");
  if (bytes == 0) return;
  if (void* p = dst.mapped())
    std::memcpy(p, src, bytes);
  else
    staged_copy(dst, const_cast<void*>(src), bytes, true);
}

void download(const BufferRange& src, void* dst, uint64_t bytes) {
  if (bytes > src.size) throw Error("readback of " + std::to_string(bytes) + " bytes from a smaller range");
  if (bytes == 0) return;
  if (const void* p = src.mapped())
    std::memcpy(dst, p, bytes);
  else
    staged_copy(src, dst, bytes, false);
}

void fill_pattern(const BufferRange& dst, uint32_t pattern) {
  uint64_t n = align_up(dst.size, 4);
  if (n == 0) return;
  if (void* p = dst.mapped()) {
    auto* w = static_cast<uint32_t*>(p);
    for (uint64_t i = 0; i < dst.size / 4; ++i) w[i] = pattern;
    return;
  }
  dst.arena->context().run_once([&](VkCommandBuffer cb) {
    vkCmdFillBuffer(cb, dst.buffer(), dst.offset, n, pattern);
    transfer_write_barrier(cb);
  });
}

}  // namespace scalehp
