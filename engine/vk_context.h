#pragma once
// The Vulkan runtime's first noun: a Context owns the instance (with the
// Khronos validation layer when asked), one device and its compute queue, a
// command pool, the pipeline cache (persisted per user) and the cache of
// compiled kernels. Everything else (Arena, Kernel, Sequence) borrows it.
//
//   scalehp::Context ctx;                       // SCALEHP_DEVICE / SCALEHP_VALIDATION
//   ContextOptions o; o.device = "llvmpipe"; scalehp::Context ctx(o);
#include <vulkan/vulkan.h>

#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace scalehp {

// The end of the message for a device limit that a tensor exceeds (maxStorageBufferRange,
// maxMemoryAllocationSize, ...), thrown as InputError: the tensors grow with the image and
// the model's input size, and the CPU backend has none of these limits.
inline constexpr const char* kTooLargeForTheDevice =
    "; too large for this Vulkan device (the CPU backend has no such limit)";

class Arena;
class Kernel;
struct KernelDesc;

// Throws scalehp::Error naming the call and the VkResult when r is an error.
void vk_check(VkResult r, const char* what);

struct DeviceInfo {
  uint32_t index = 0;
  std::string name;
  std::string type;    // "discrete", "integrated", "virtual", "cpu", "other"
  std::string driver;  // driver name and info, e.g. "llvmpipe (Mesa 22.3.6 (LLVM 15.0.6))"
  uint32_t api_version = 0;
  uint32_t driver_version = 0;
  uint32_t vendor_id = 0, device_id = 0;
  uint8_t uuid[VK_UUID_SIZE] = {};
  uint32_t subgroup_size = 0;
  bool subgroup_size_control = false;  // VK_EXT_subgroup_size_control / Vulkan 1.3
  uint32_t max_shared_memory = 0;
  uint32_t max_workgroup_invocations = 0;
  uint32_t max_workgroup_count[3] = {};
  uint64_t max_storage_buffer_range = 0;
  uint64_t max_texel_buffer_elements = 0;
  uint64_t max_memory_allocation = 0;
  uint64_t min_storage_offset_alignment = 0;
  uint64_t min_texel_offset_alignment = 0;
  uint32_t max_push_constants = 0;
  uint64_t device_memory = 0;              // size of the largest device-local heap
  bool host_visible_device_local = false;  // its main heap is host-visible: arenas are zero-copy
  bool timestamps = false;
  float timestamp_period_ns = 0;
  uint32_t subgroup_operations = 0;  // VkSubgroupFeatureFlags in compute shaders
  std::string unusable;              // why the engine cannot run on it; empty when it can
};

// Why a device with this Vulkan version and these subgroup operations in
// compute shaders cannot run the engine's shaders; empty when it can.
std::string device_unusable(uint32_t api_version, uint32_t compute_subgroup_operations);

// The device a Context takes: `want` is an index or a name substring (an
// explicit choice, taken even when unusable); empty prefers a usable discrete
// GPU, then a usable integrated one, then any usable device.
uint32_t choose_device(const std::vector<DeviceInfo>& devices, const std::string& want);

std::string api_version_str(uint32_t v);

struct ContextOptions {
  // Device index ("0") or a case-insensitive substring of its name. Empty:
  // $SCALEHP_DEVICE, else the first discrete GPU, else the first device.
  std::string device;
  // Khronos validation layer: -1 follows $SCALEHP_VALIDATION (on when "1").
  int validation = -1;
  // Lowers maxStorageBufferRange below the device's (0: the device's), so
  // that tests exercise the row-splitting paths on small tensors.
  uint64_t storage_range_limit = 0;
  // Lowers maxMemoryAllocationSize likewise (0: the device's), so that tests
  // see activations split over several arenas without gigabytes of them.
  uint64_t allocation_limit = 0;
  // Never map device arenas: uploads and readbacks go through staging copies
  // as on a discrete GPU (tests exercise that path on lavapipe).
  bool force_staging = false;
  // Raises the offset alignment of every binding to at least this many bytes
  // (a power of two; 0: the device's), as devices with a 64- or 256-byte
  // minStorageBufferOffsetAlignment require.
  uint64_t min_alignment = 0;
  // $SCALEHP_FORCE_STAGING=1 and $SCALEHP_MIN_ALIGNMENT=BYTES set the two above
  // for every context of a process, to run a whole suite as such a device.
};

// Every device the loader reports (an instance without validation).
std::vector<DeviceInfo> list_devices();

// Refuses (InputError) a value of SCALEHP_VALIDATION, SCALEHP_FORCE_STAGING or
// SCALEHP_MIN_ALIGNMENT that a Context would refuse, for a program that checks its
// environment before it knows whether it will make one (`scalehp` at every command).
void check_environment();

// Validation messages are reported here as well as recorded in the Context, so
// that a test harness can turn each one into a failure of the running test.
using ValidationHook = std::function<void(const std::string& message)>;
void set_validation_hook(ValidationHook hook);

// One Vulkan instance, device and compute queue. Use a Context from one thread
// at a time: its queue, its one-shot command buffer and its staging arena are
// not guarded (an Engine owns its own Context; use one Engine per thread).
class Context {
 public:
  explicit Context(const ContextOptions& options = {});
  ~Context();
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;

  const DeviceInfo& info() const { return info_; }
  bool force_staging() const { return force_staging_; }
  bool validation() const { return validation_; }
  // Every validation warning or error since creation (or the last clear).
  std::vector<std::string> validation_messages() const;
  void clear_validation_messages();

  VkInstance instance() const { return instance_; }
  VkPhysicalDevice physical() const { return physical_; }
  VkDevice device() const { return device_; }
  VkQueue queue() const { return queue_; }
  uint32_t queue_family() const { return queue_family_; }
  VkCommandPool command_pool() const { return command_pool_; }
  VkPipelineCache pipeline_cache() const { return pipeline_cache_; }

  // Offset alignment that satisfies storage and texel bindings (and 16 bytes,
  // so that any tensor can be read as RGBA32F).
  uint64_t alignment() const { return alignment_; }
  const VkPhysicalDeviceMemoryProperties& memory_properties() const { return memory_; }

  // The kernel for this description, created once and cached (pipelines are
  // created through the persisted VkPipelineCache).
  Kernel& kernel(const KernelDesc& desc);
  // Writes the pipeline cache file now (also done on destruction).
  void save_pipeline_cache();
  std::string pipeline_cache_path() const { return cache_path_; }

  // Records `record` into the context's one-shot command buffer, submits it
  // and waits. The command buffer and its fence are made once and reused.
  void run_once(const std::function<void(VkCommandBuffer)>& record);

  // A host-visible arena of at least `bytes` for staged uploads and readbacks
  // (the device is not zero-copy). It is kept and reused by the next staged
  // copy, and replaced by a larger one when a copy needs more; a copy above
  // kMaxKeptStaging gets an arena of its own, freed after it. Not reentrant:
  // the arena is valid until the next call.
  Arena& staging(uint64_t bytes);
  static constexpr uint64_t kMaxKeptStaging = uint64_t(64) << 20;
  // Staging arenas allocated so far (the cost a staged copy avoids when it
  // finds the kept one large enough).
  uint64_t staging_allocations() const { return staging_allocations_; }

  void record_message(const std::string& m);

 private:
  void release();

  DeviceInfo info_;
  bool validation_ = false;
  bool force_staging_ = false;
  VkInstance instance_ = VK_NULL_HANDLE;
  VkDebugUtilsMessengerEXT messenger_ = VK_NULL_HANDLE;
  VkPhysicalDevice physical_ = VK_NULL_HANDLE;
  VkDevice device_ = VK_NULL_HANDLE;
  VkQueue queue_ = VK_NULL_HANDLE;
  uint32_t queue_family_ = 0;
  VkCommandPool command_pool_ = VK_NULL_HANDLE;
  VkPipelineCache pipeline_cache_ = VK_NULL_HANDLE;
  std::string cache_path_;
  uint64_t alignment_ = 16;
  VkPhysicalDeviceMemoryProperties memory_{};
  mutable std::mutex messages_mutex_;
  std::vector<std::string> messages_;
  std::map<std::string, std::unique_ptr<Kernel>> kernels_;
  VkCommandBuffer once_cb_ = VK_NULL_HANDLE;
  VkFence once_fence_ = VK_NULL_HANDLE;
  std::unique_ptr<Arena> staging_, staging_oversize_;
  uint64_t staging_allocations_ = 0;
};

}  // namespace scalehp
