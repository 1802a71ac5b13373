#include "vk_context.h"

#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "error.h"
#include "file_bytes.h"
#include "vk_kernel.h"
#include "vk_memory.h"

namespace scalehp {

// The name of a VkResult, for the errors a driver or loader gives most.
static const char* result_name(VkResult r) {
  switch (r) {
    case VK_ERROR_OUT_OF_HOST_MEMORY:
      return "VK_ERROR_OUT_OF_HOST_MEMORY";
    case VK_ERROR_OUT_OF_DEVICE_MEMORY:
      return "VK_ERROR_OUT_OF_DEVICE_MEMORY";
    case VK_ERROR_INITIALIZATION_FAILED:
      return "VK_ERROR_INITIALIZATION_FAILED";
    case VK_ERROR_DEVICE_LOST:
      return "VK_ERROR_DEVICE_LOST";
    case VK_ERROR_MEMORY_MAP_FAILED:
      return "VK_ERROR_MEMORY_MAP_FAILED";
    case VK_ERROR_LAYER_NOT_PRESENT:
      return "VK_ERROR_LAYER_NOT_PRESENT";
    case VK_ERROR_EXTENSION_NOT_PRESENT:
      return "VK_ERROR_EXTENSION_NOT_PRESENT";
    case VK_ERROR_FEATURE_NOT_PRESENT:
      return "VK_ERROR_FEATURE_NOT_PRESENT";
    case VK_ERROR_INCOMPATIBLE_DRIVER:
      return "VK_ERROR_INCOMPATIBLE_DRIVER";
    case VK_ERROR_TOO_MANY_OBJECTS:
      return "VK_ERROR_TOO_MANY_OBJECTS";
    case VK_ERROR_FORMAT_NOT_SUPPORTED:
      return "VK_ERROR_FORMAT_NOT_SUPPORTED";
    case VK_ERROR_FRAGMENTED_POOL:
      return "VK_ERROR_FRAGMENTED_POOL";
    case VK_ERROR_OUT_OF_POOL_MEMORY:
      return "VK_ERROR_OUT_OF_POOL_MEMORY";
    default:
      return nullptr;
  }
}

void vk_check(VkResult r, const char* what) {
  if (r >= 0) return;
  const char* name = result_name(r);
  // The loader's own reasons (a driver manifest that does not parse, a library that does not
  // load) come back as any of these, and are printed only when it is asked to.
  const bool loader =
      !std::strcmp(what, "vkCreateInstance") || !std::strcmp(what, "vkEnumeratePhysicalDevices");
  throw Error(std::string("Vulkan: ") + what + " failed with VkResult " + std::to_string(int(r)) +
              (name ? std::string(" (") + name + ")" : "") +
              (loader ? "; VK_LOADER_DEBUG=error,warn shows what the Vulkan loader found" : ""));
}

std::string api_version_str(uint32_t v) {
  return std::to_string(VK_API_VERSION_MAJOR(v)) + "." + std::to_string(VK_API_VERSION_MINOR(v)) + "." +
         std::to_string(VK_API_VERSION_PATCH(v));
}

static ValidationHook& validation_hook() {
  static ValidationHook hook;
  return hook;
}
void set_validation_hook(ValidationHook hook) { validation_hook() = std::move(hook); }

static VKAPI_ATTR VkBool32 VKAPI_CALL on_message(VkDebugUtilsMessageSeverityFlagBitsEXT severity,
                                                 VkDebugUtilsMessageTypeFlagsEXT,
                                                 const VkDebugUtilsMessengerCallbackDataEXT* data,
                                                 void* user) {
  std::string m = (severity & VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT) ? "error: " : "warning: ";
  m += data->pMessage ? data->pMessage : "(no message)";
  static_cast<Context*>(user)->record_message(m);
  return VK_FALSE;
}

void Context::record_message(const std::string& m) {
  {
    std::lock_guard<std::mutex> lock(messages_mutex_);
    messages_.push_back(m);
  }
  if (validation_hook()) validation_hook()(m);
}

std::vector<std::string> Context::validation_messages() const {
  std::lock_guard<std::mutex> lock(messages_mutex_);
  return messages_;
}

void Context::clear_validation_messages() {
  std::lock_guard<std::mutex> lock(messages_mutex_);
  messages_.clear();
}

static bool has_layer(const char* name) {
  uint32_t n = 0;
  vkEnumerateInstanceLayerProperties(&n, nullptr);
  std::vector<VkLayerProperties> layers(n);
  vkEnumerateInstanceLayerProperties(&n, layers.data());
  for (auto& l : layers)
    if (!std::strcmp(l.layerName, name)) return true;
  return false;
}

static bool layer_has_extension(const char* layer, const char* extension) {
  uint32_t n = 0;
  vkEnumerateInstanceExtensionProperties(layer, &n, nullptr);
  std::vector<VkExtensionProperties> exts(n);
  vkEnumerateInstanceExtensionProperties(layer, &n, exts.data());
  for (auto& e : exts)
    if (!std::strcmp(e.extensionName, extension)) return true;
  return false;
}

static VkInstance make_instance(bool validation, VkDebugUtilsMessengerCreateInfoEXT* messenger) {
  VkApplicationInfo app{VK_STRUCTURE_TYPE_APPLICATION_INFO};
  app.pApplicationName = "scalehp";
  app.pEngineName = "scalehp";
  app.apiVersion = VK_API_VERSION_1_1;
  uint32_t loader = VK_API_VERSION_1_0;
  vkEnumerateInstanceVersion(&loader);
  if (loader >= VK_API_VERSION_1_3) app.apiVersion = VK_API_VERSION_1_3;
  const char* layer = "VK_LAYER_KHRONOS_validation";
  VkInstanceCreateInfo ci{VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO};
  ci.pApplicationInfo = &app;
  // With the layer, synchronization validation too: the core checks see API misuse only, and a
  // missing barrier between two dispatches (which lavapipe, running them in order, never shows)
  // is what breaks on a GPU that overlaps them.
  const char* exts[] = {VK_EXT_DEBUG_UTILS_EXTENSION_NAME, VK_EXT_VALIDATION_FEATURES_EXTENSION_NAME};
  const VkValidationFeatureEnableEXT enables[] = {
      VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION_EXT};
  VkValidationFeaturesEXT features{VK_STRUCTURE_TYPE_VALIDATION_FEATURES_EXT};
  features.enabledValidationFeatureCount = 1;
  features.pEnabledValidationFeatures = enables;
  if (validation) {
    if (!has_layer(layer))
      throw Error(
          "validation was requested (SCALEHP_VALIDATION=1) but VK_LAYER_KHRONOS_validation is not "
          "installed: install the Debian package 'vulkan-validationlayers'");
    if (!layer_has_extension(layer, VK_EXT_VALIDATION_FEATURES_EXTENSION_NAME))
      throw Error(std::string("validation was requested (SCALEHP_VALIDATION=1) but this ") + layer +
                  " lacks " + VK_EXT_VALIDATION_FEATURES_EXTENSION_NAME +
                  ", which synchronization validation needs: install a newer 'vulkan-validationlayers'");
    ci.enabledLayerCount = 1;
    ci.ppEnabledLayerNames = &layer;
    ci.enabledExtensionCount = 2;
    ci.ppEnabledExtensionNames = exts;
    features.pNext = messenger;  // the messenger also reports problems of vkCreateInstance itself
    ci.pNext = &features;
  }
  VkInstance instance = VK_NULL_HANDLE;
  VkResult r = vkCreateInstance(&ci, nullptr, &instance);
  if (r == VK_ERROR_INCOMPATIBLE_DRIVER)
    throw Error("no Vulkan driver found: install 'mesa-vulkan-drivers' (lavapipe) or your GPU's driver");
  vk_check(r, "vkCreateInstance");
  return instance;
}

static const char* type_name(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU:
      return "discrete";
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU:
      return "integrated";
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU:
      return "virtual";
    case VK_PHYSICAL_DEVICE_TYPE_CPU:
      return "cpu";
    default:
      return "other";
  }
}

static DeviceInfo describe(VkPhysicalDevice pd, uint32_t index) {
  DeviceInfo d;
  d.index = index;
  VkPhysicalDeviceProperties base{};
  vkGetPhysicalDeviceProperties(pd, &base);
  VkPhysicalDeviceSubgroupProperties sub{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SUBGROUP_PROPERTIES};
  VkPhysicalDeviceDriverProperties drv{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES};
  VkPhysicalDeviceProperties2 p2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
  p2.pNext = &sub;
  bool has_driver_props = base.apiVersion >= VK_API_VERSION_1_2;
  if (has_driver_props) sub.pNext = &drv;
  vkGetPhysicalDeviceProperties2(pd, &p2);
  const VkPhysicalDeviceLimits& L = base.limits;
  d.name = base.deviceName;
  d.type = type_name(base.deviceType);
  d.driver = has_driver_props ? std::string(drv.driverName) + " (" + drv.driverInfo + ")" : "unknown";
  d.api_version = base.apiVersion;
  d.driver_version = base.driverVersion;
  d.vendor_id = base.vendorID;
  d.device_id = base.deviceID;
  std::memcpy(d.uuid, base.pipelineCacheUUID, VK_UUID_SIZE);
  d.subgroup_size = sub.subgroupSize;
  d.subgroup_operations = (sub.supportedStages & VK_SHADER_STAGE_COMPUTE_BIT) ? sub.supportedOperations : 0u;
  d.unusable = device_unusable(base.apiVersion, d.subgroup_operations);
  d.max_shared_memory = L.maxComputeSharedMemorySize;
  d.max_workgroup_invocations = L.maxComputeWorkGroupInvocations;
  for (int i = 0; i < 3; ++i) d.max_workgroup_count[i] = L.maxComputeWorkGroupCount[i];
  d.max_storage_buffer_range = L.maxStorageBufferRange;
  d.max_texel_buffer_elements = L.maxTexelBufferElements;
  d.min_storage_offset_alignment = L.minStorageBufferOffsetAlignment;
  d.min_texel_offset_alignment = L.minTexelBufferOffsetAlignment;
  d.max_push_constants = L.maxPushConstantsSize;
  d.timestamp_period_ns = L.timestampPeriod;
  d.timestamps = L.timestampComputeAndGraphics;
  VkPhysicalDeviceMaintenance3Properties m3{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_3_PROPERTIES};
  VkPhysicalDeviceProperties2 q2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
  q2.pNext = &m3;
  vkGetPhysicalDeviceProperties2(pd, &q2);
  d.max_memory_allocation = m3.maxMemoryAllocationSize;
  if (base.apiVersion >= VK_API_VERSION_1_3) {
    VkPhysicalDeviceVulkan13Features f13{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_3_FEATURES};
    VkPhysicalDeviceFeatures2 f2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
    f2.pNext = &f13;
    vkGetPhysicalDeviceFeatures2(pd, &f2);
    d.subgroup_size_control = f13.subgroupSizeControl && f13.computeFullSubgroups;
  }
  VkPhysicalDeviceMemoryProperties mem{};
  vkGetPhysicalDeviceMemoryProperties(pd, &mem);
  for (uint32_t i = 0; i < mem.memoryHeapCount; ++i)
    if (mem.memoryHeaps[i].flags & VK_MEMORY_HEAP_DEVICE_LOCAL_BIT)
      d.device_memory = std::max<uint64_t>(d.device_memory, mem.memoryHeaps[i].size);
  const VkMemoryPropertyFlags zero_copy = VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT |
                                          VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT |
                                          VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
  const std::vector<uint32_t> order = arena_memory_types(mem, ~0u, false);  // what device arenas take
  d.host_visible_device_local =
      !order.empty() && (mem.memoryTypes[order[0]].propertyFlags & zero_copy) == zero_copy;
  return d;
}

static std::vector<VkPhysicalDevice> physical_devices(VkInstance instance) {
  uint32_t n = 0;
  vk_check(vkEnumeratePhysicalDevices(instance, &n, nullptr), "vkEnumeratePhysicalDevices");
  std::vector<VkPhysicalDevice> all(n);
  vk_check(vkEnumeratePhysicalDevices(instance, &n, all.data()), "vkEnumeratePhysicalDevices");
  return all;
}

std::vector<DeviceInfo> list_devices() {
  VkInstance instance = make_instance(false, nullptr);
  std::vector<DeviceInfo> out;
  try {
    auto all = physical_devices(instance);
    for (uint32_t i = 0; i < all.size(); ++i) out.push_back(describe(all[i], i));
  } catch (...) {
    vkDestroyInstance(instance, nullptr);
    throw;
  }
  vkDestroyInstance(instance, nullptr);
  return out;
}

static std::string lower(std::string s) {
  for (char& c : s) c = char(std::tolower((unsigned char)c));
  return s;
}

std::string device_unusable(uint32_t api_version, uint32_t ops) {
  if (api_version < VK_API_VERSION_1_1)
    return "it supports Vulkan " + api_version_str(api_version) + " only, and the shaders need 1.1";
  const uint32_t need = VK_SUBGROUP_FEATURE_BASIC_BIT | VK_SUBGROUP_FEATURE_ARITHMETIC_BIT;
  if ((ops & need) != need)
    return "it has no subgroup arithmetic in compute shaders, which layernorm, groupnorm and softmax "
           "reduce with (subgroupAdd, subgroupMax)";
  return "";
}

uint32_t choose_device(const std::vector<DeviceInfo>& infos, const std::string& want) {
  if (infos.empty())
    throw Error("no Vulkan device found: install 'mesa-vulkan-drivers' (lavapipe) or a GPU driver");
  if (!want.empty()) {
    bool digits =
        std::all_of(want.begin(), want.end(), [](char c) { return std::isdigit((unsigned char)c); });
    if (digits) {
      // Past 9 significant digits no device has the index: std::stoul threw std::out_of_range
      // ("error: stoul") for a number beyond an unsigned long.
      const size_t lead = std::min(want.find_first_not_of('0'), want.size() - 1);
      const unsigned long i = want.size() - lead <= 9 ? std::stoul(want.substr(lead)) : ~0ul;
      if (i >= infos.size())
        throw InputError("device " + want + " does not exist (" + std::to_string(infos.size()) + " device" +
                         (infos.size() == 1 ? "" : "s") + "; see `scalehp devices`)");
      return uint32_t(i);
    }
    for (const auto& d : infos)
      if (lower(d.name).find(lower(want)) != std::string::npos) return d.index;
    throw InputError("no Vulkan device's name contains '" + want + "' (see `scalehp devices`)");
  }
  for (const char* type : {"discrete", "integrated", ""})
    for (const auto& d : infos)
      if (d.unusable.empty() && (!*type || d.type == type)) return d.index;
  return 0;  // none can: the Context says why
}

static std::string cache_dir() {
  // A relative XDG_CACHE_HOME is to be ignored (the XDG base directory specification): it
  // made ./NAME/scalehp in whatever directory the run started in.
  const char* xdg = std::getenv("XDG_CACHE_HOME");
  if (xdg && *xdg == '/') return std::string(xdg) + "/scalehp";
  const char* home = std::getenv("HOME");
  if (home && *home) return std::string(home) + "/.cache/scalehp";
  return "";
}

// The pipeline cache's bytes, or none: a cache that cannot be read only costs
// compile time. Only a regular file is read: at a directory the read threw
// ("basic_filebuf::underflow"), at a FIFO it waited forever.
static std::vector<char> read_cache_file(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) return {};
  try {
    std::ifstream f(path, std::ios::binary);
    if (!f) return {};
    return std::vector<char>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  } catch (const std::exception&) {
    return {};
  }
}

// $NAME as a switch: off when unset or empty, "0" or "1" else. Any other value
// ("yes", "true") is refused rather than taken as off: a user who asked for
// validation must not get a run without it.
static bool flag_from_environment(const char* name) {
  const char* v = std::getenv(name);
  if (!v || !*v) return false;
  const std::string s = v;
  if (s != "0" && s != "1") throw InputError(std::string(name) + "='" + s + "' must be 1 (on) or 0 (off)");
  return s == "1";
}

// $SCALEHP_MIN_ALIGNMENT: 0 when unset, else a power of two from 16 to 65536.
static uint64_t alignment_from_environment() {
  const char* v = std::getenv("SCALEHP_MIN_ALIGNMENT");
  if (!v || !*v) return 0;
  char* end = nullptr;
  const unsigned long long a = std::strtoull(v, &end, 10);
  if (*end || a < 16 || a > 65536 || (a & (a - 1)))
    throw InputError(std::string("SCALEHP_MIN_ALIGNMENT='") + v +
                     "' is not a power of two from 16 to 65536 (bytes)");
  return a;
}

void check_environment() {
  flag_from_environment("SCALEHP_VALIDATION");
  flag_from_environment("SCALEHP_FORCE_STAGING");
  alignment_from_environment();
}

Context::Context(const ContextOptions& options) : force_staging_(options.force_staging) {
  if (flag_from_environment("SCALEHP_FORCE_STAGING")) force_staging_ = true;
  if (options.min_alignment && (options.min_alignment & (options.min_alignment - 1)))
    throw Error("ContextOptions::min_alignment " + std::to_string(options.min_alignment) +
                " is not a power of two");
  const uint64_t min_alignment = std::max<uint64_t>(options.min_alignment, alignment_from_environment());
  const bool env_validation = flag_from_environment("SCALEHP_VALIDATION");
  validation_ = options.validation >= 0 ? options.validation == 1 : env_validation;
  VkDebugUtilsMessengerCreateInfoEXT mci{VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT};
  mci.messageSeverity =
      VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT | VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT;
  mci.messageType = VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT |
                    VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT |
                    VK_DEBUG_UTILS_MESSAGE_TYPE_PERFORMANCE_BIT_EXT;
  mci.pfnUserCallback = on_message;
  mci.pUserData = this;
  instance_ = make_instance(validation_, &mci);
  try {
    if (validation_) {
      auto create = reinterpret_cast<PFN_vkCreateDebugUtilsMessengerEXT>(
          vkGetInstanceProcAddr(instance_, "vkCreateDebugUtilsMessengerEXT"));
      if (!create) throw Error("validation layer present but vkCreateDebugUtilsMessengerEXT is missing");
      vk_check(create(instance_, &mci, nullptr, &messenger_), "vkCreateDebugUtilsMessengerEXT");
    }
    auto all = physical_devices(instance_);
    std::vector<DeviceInfo> infos;
    for (uint32_t i = 0; i < all.size(); ++i) infos.push_back(describe(all[i], i));
    std::string want = options.device;
    if (want.empty() && std::getenv("SCALEHP_DEVICE")) want = std::getenv("SCALEHP_DEVICE");
    uint32_t pick = choose_device(infos, want);
    physical_ = all[pick];
    info_ = infos[pick];
    if (!info_.unusable.empty())
      throw Error("Vulkan device " + std::to_string(pick) + " (" + info_.name +
                  ") cannot run the engine: " + info_.unusable +
                  "; choose another with SCALEHP_DEVICE (`scalehp devices` lists them) or "
                  "run with --backend cpu");
    if (options.storage_range_limit)
      info_.max_storage_buffer_range = std::min(info_.max_storage_buffer_range, options.storage_range_limit);
    if (options.allocation_limit)
      info_.max_memory_allocation = std::min(info_.max_memory_allocation, options.allocation_limit);
    vkGetPhysicalDeviceMemoryProperties(physical_, &memory_);
    alignment_ = std::max<uint64_t>(
        {16, info_.min_storage_offset_alignment, info_.min_texel_offset_alignment, min_alignment});

    uint32_t nq = 0;
    vkGetPhysicalDeviceQueueFamilyProperties(physical_, &nq, nullptr);
    std::vector<VkQueueFamilyProperties> families(nq);
    vkGetPhysicalDeviceQueueFamilyProperties(physical_, &nq, families.data());
    int family = -1;
    for (uint32_t i = 0; i < nq && family < 0; ++i)  // prefer a compute-only queue
      if ((families[i].queueFlags & VK_QUEUE_COMPUTE_BIT) &&
          !(families[i].queueFlags & VK_QUEUE_GRAPHICS_BIT) && families[i].timestampValidBits)
        family = int(i);
    for (uint32_t i = 0; i < nq && family < 0; ++i)
      if (families[i].queueFlags & VK_QUEUE_COMPUTE_BIT) family = int(i);
    if (family < 0) throw Error("device " + info_.name + " has no compute queue");
    queue_family_ = uint32_t(family);
    if (!families[queue_family_].timestampValidBits) info_.timestamps = false;

    float priority = 1.0f;
    VkDeviceQueueCreateInfo qci{VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO};
    qci.queueFamilyIndex = queue_family_;
    qci.queueCount = 1;
    qci.pQueuePriorities = &priority;
    VkPhysicalDeviceVulkan13Features f13{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_3_FEATURES};
    f13.subgroupSizeControl = info_.subgroup_size_control;
    f13.computeFullSubgroups = info_.subgroup_size_control;
    VkDeviceCreateInfo dci{VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO};
    dci.queueCreateInfoCount = 1;
    dci.pQueueCreateInfos = &qci;
    if (info_.subgroup_size_control) dci.pNext = &f13;
    vk_check(vkCreateDevice(physical_, &dci, nullptr, &device_), "vkCreateDevice");
    vkGetDeviceQueue(device_, queue_family_, 0, &queue_);

    VkCommandPoolCreateInfo pci{VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO};
    pci.flags = VK_COMMAND_POOL_CREATE_RESET_COMMAND_BUFFER_BIT;
    pci.queueFamilyIndex = queue_family_;
    vk_check(vkCreateCommandPool(device_, &pci, nullptr, &command_pool_), "vkCreateCommandPool");

    // The pipeline cache file is keyed by the device's pipelineCacheUUID; the
    // driver validates the header again and ignores data it cannot use.
    std::string dir = cache_dir();
    std::vector<char> blob;
    if (!dir.empty()) {
      char uuid[2 * VK_UUID_SIZE + 1];
      for (unsigned i = 0; i < VK_UUID_SIZE; ++i) std::snprintf(uuid + 2 * i, 3, "%02x", info_.uuid[i]);
      cache_path_ = dir + "/pipelines-" + uuid + ".bin";
      blob = read_cache_file(cache_path_);
    }
    VkPipelineCacheCreateInfo cci{VK_STRUCTURE_TYPE_PIPELINE_CACHE_CREATE_INFO};
    cci.initialDataSize = blob.size();
    cci.pInitialData = blob.empty() ? nullptr : blob.data();
    if (vkCreatePipelineCache(device_, &cci, nullptr, &pipeline_cache_) != VK_SUCCESS) {
      cci.initialDataSize = 0;  // a corrupt file: start empty
      cci.pInitialData = nullptr;
      vk_check(vkCreatePipelineCache(device_, &cci, nullptr, &pipeline_cache_), "vkCreatePipelineCache");
    }
  } catch (...) {
    release();
    throw;
  }
}

void Context::save_pipeline_cache() {
  if (!pipeline_cache_ || cache_path_.empty()) return;
  size_t n = 0;
  if (vkGetPipelineCacheData(device_, pipeline_cache_, &n, nullptr) != VK_SUCCESS || n == 0) return;
  std::vector<char> data(n);
  if (vkGetPipelineCacheData(device_, pipeline_cache_, &n, data.data()) != VK_SUCCESS) return;
  // Never into a FIFO or a device (write_file_bytes writes through them): a FIFO
  // there would block the exit until something read it.
  std::error_code ec;
  const auto status = std::filesystem::status(cache_path_, ec);
  if (std::filesystem::exists(status) && !std::filesystem::is_regular_file(status)) return;
  std::string dir = cache_path_.substr(0, cache_path_.rfind('/'));
  std::string parent = dir.substr(0, dir.rfind('/'));
  mkdir(parent.c_str(), 0755);
  mkdir(dir.c_str(), 0755);
  // Whole or not at all (write_file_bytes), so that concurrent processes never read half a
  // file; an unwritable cache directory only costs compile time.
  try {
    write_file_bytes(cache_path_, data.data(), n);
  } catch (const Error&) {
  }
}

Context::~Context() { release(); }

void Context::release() {
  if (device_) {
    vkDeviceWaitIdle(device_);
    kernels_.clear();
    staging_.reset();
    staging_oversize_.reset();
    if (once_fence_) vkDestroyFence(device_, once_fence_, nullptr);
    once_fence_ = VK_NULL_HANDLE;
    save_pipeline_cache();
    if (pipeline_cache_) vkDestroyPipelineCache(device_, pipeline_cache_, nullptr);
    if (command_pool_) vkDestroyCommandPool(device_, command_pool_, nullptr);
    vkDestroyDevice(device_, nullptr);
    device_ = VK_NULL_HANDLE;
  }
  if (messenger_) {
    auto destroy = reinterpret_cast<PFN_vkDestroyDebugUtilsMessengerEXT>(
        vkGetInstanceProcAddr(instance_, "vkDestroyDebugUtilsMessengerEXT"));
    if (destroy) destroy(instance_, messenger_, nullptr);
    messenger_ = VK_NULL_HANDLE;
  }
  if (instance_) vkDestroyInstance(instance_, nullptr);
  instance_ = VK_NULL_HANDLE;
}

Kernel& Context::kernel(const KernelDesc& desc) {
  std::string key = desc.key();
  auto it = kernels_.find(key);
  if (it != kernels_.end()) return *it->second;
  auto k = std::make_unique<Kernel>(*this, desc);
  Kernel& ref = *k;
  kernels_.emplace(key, std::move(k));
  return ref;
}

void Context::run_once(const std::function<void(VkCommandBuffer)>& record) {
  if (!once_cb_) {
    VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
    ai.commandPool = command_pool_;
    ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
    ai.commandBufferCount = 1;
    vk_check(vkAllocateCommandBuffers(device_, &ai, &once_cb_), "vkAllocateCommandBuffers");
  }
  if (!once_fence_) {
    VkFenceCreateInfo fci{VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
    vk_check(vkCreateFence(device_, &fci, nullptr, &once_fence_), "vkCreateFence");
  }
  // The pool allows resetting single buffers; vkBeginCommandBuffer resets it.
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  bi.flags = VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT;
  vk_check(vkBeginCommandBuffer(once_cb_, &bi), "vkBeginCommandBuffer");
  try {
    record(once_cb_);
  } catch (...) {
    vkResetCommandBuffer(once_cb_, 0);  // leave it ready for the next run_once
    throw;
  }
  vk_check(vkEndCommandBuffer(once_cb_), "vkEndCommandBuffer");
  vk_check(vkResetFences(device_, 1, &once_fence_), "vkResetFences");
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &once_cb_;
  vk_check(vkQueueSubmit(queue_, 1, &si, once_fence_), "vkQueueSubmit");
  vk_check(vkWaitForFences(device_, 1, &once_fence_, VK_TRUE, UINT64_MAX), "vkWaitForFences");
}

Arena& Context::staging(uint64_t bytes) {
  staging_oversize_.reset();
  if (staging_ && staging_->size() >= bytes) return *staging_;
  ++staging_allocations_;
  if (bytes > kMaxKeptStaging) {
    staging_oversize_ = std::make_unique<Arena>(*this, bytes, "staging", true);
    return *staging_oversize_;
  }
  // Grow geometrically so that a run of slightly larger copies allocates a few times only.
  const uint64_t size = std::min(kMaxKeptStaging, std::max(bytes, staging_ ? 2 * staging_->size() : bytes));
  staging_.reset();
  staging_ = std::make_unique<Arena>(*this, size, "staging", true);
  return *staging_;
}

}  // namespace scalehp
