// `scalehp devices`: every Vulkan device and the limits the engine cares about.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <utility>

#include "command.h"
#include "error.h"
#include "vk_context.h"

namespace {

std::string mib(uint64_t b) {
  char s[32];
  std::snprintf(s, sizeof s, b >= (1ull << 30) ? "%.1f GiB" : "%.0f MiB",
                b >= (1ull << 30) ? double(b) / (1ull << 30) : double(b) / (1 << 20));
  return s;
}

std::string subgroup_ops(uint32_t ops) {
  const std::pair<uint32_t, const char*> names[] = {
      {VK_SUBGROUP_FEATURE_BASIC_BIT, "basic"},
      {VK_SUBGROUP_FEATURE_VOTE_BIT, "vote"},
      {VK_SUBGROUP_FEATURE_ARITHMETIC_BIT, "arithmetic"},
      {VK_SUBGROUP_FEATURE_BALLOT_BIT, "ballot"},
      {VK_SUBGROUP_FEATURE_SHUFFLE_BIT, "shuffle"},
      {VK_SUBGROUP_FEATURE_SHUFFLE_RELATIVE_BIT, "shuffle_relative"},
      {VK_SUBGROUP_FEATURE_CLUSTERED_BIT, "clustered"},
      {VK_SUBGROUP_FEATURE_QUAD_BIT, "quad"}};
  std::string s;
  for (const auto& [bit, name] : names)
    if (ops & bit) s += (s.empty() ? "" : ", ") + std::string(name);
  return s.empty() ? "none" : s;
}

int run_devices(const std::vector<std::string>& args) {
  if (scalehp::cli::wants_help(args)) {
    std::printf(
        "usage: scalehp devices\n\nLists every Vulkan device; '*' marks the one used by default "
        "(SCALEHP_DEVICE=index or name substring overrides).\n");
    return 0;
  }
  if (!args.empty()) throw scalehp::InputError("unexpected argument '" + args[0] + "'");
  auto devices = scalehp::list_devices();
  if (devices.empty()) throw scalehp::Error("no Vulkan device found");
  std::string want;  // the device a Context would pick
  if (const char* env = std::getenv("SCALEHP_DEVICE")) want = env;
  // A SCALEHP_DEVICE that picks none is said after the list, which is what its user needs.
  std::string refused;
  uint32_t pick = 0;
  try {
    pick = scalehp::choose_device(devices, want);
  } catch (const scalehp::InputError& e) {
    refused = e.what();
    pick = uint32_t(devices.size());
  }
  for (const auto& d : devices) {
    const bool chosen = d.index == pick && d.unusable.empty();
    std::printf("%s%u: %s\n", chosen ? "*" : " ", d.index, d.name.c_str());
    if (!d.unusable.empty()) std::printf("    cannot run the engine:    %s\n", d.unusable.c_str());
    std::printf("    type                      %s\n", d.type.c_str());
    std::printf("    driver                    %s\n", d.driver.c_str());
    std::printf("    Vulkan API                %s\n", scalehp::api_version_str(d.api_version).c_str());
    std::printf("    vendor / device id        0x%04x / 0x%04x\n", d.vendor_id, d.device_id);
    std::printf("    subgroup size             %u%s\n", d.subgroup_size,
                d.subgroup_size_control ? " (size control supported)" : "");
    std::printf("    subgroup ops (compute)    %s\n", subgroup_ops(d.subgroup_operations).c_str());
    std::printf("    shared memory             %u KiB\n", d.max_shared_memory / 1024);
    std::printf("    max workgroup invocations %u\n", d.max_workgroup_invocations);
    std::printf("    max workgroup count       %u x %u x %u\n", d.max_workgroup_count[0],
                d.max_workgroup_count[1], d.max_workgroup_count[2]);
    std::printf("    max storage buffer range  %s\n", mib(d.max_storage_buffer_range).c_str());
    std::printf("    max texel buffer elements %llu\n", (unsigned long long)d.max_texel_buffer_elements);
    std::printf("    max memory allocation     %s\n", mib(d.max_memory_allocation).c_str());
    std::printf("    device-local memory       %s%s\n", mib(d.device_memory).c_str(),
                d.host_visible_device_local ? " (host-visible: zero-copy)" : "");
    std::printf("    offset alignment          storage %llu, texel %llu\n",
                (unsigned long long)d.min_storage_offset_alignment,
                (unsigned long long)d.min_texel_offset_alignment);
    std::printf("    push constants            %u bytes\n", d.max_push_constants);
    std::printf("    timestamps                %s\n", d.timestamps ? "yes" : "no");
  }
  if (!refused.empty()) {
    scalehp::cli::flush_stdout();
    for (const char* pointer : {" (see `scalehp devices`)", "; see `scalehp devices`"})  // this is it
      if (const size_t at = refused.find(pointer); at != std::string::npos)
        refused.erase(at, std::strlen(pointer));
    throw scalehp::InputError("SCALEHP_DEVICE='" + want + "' picks none of these devices, so every command " +
                              "that runs on Vulkan refuses it: " + refused);
  }
  return 0;
}

}  // namespace

SCALEHP_COMMAND(devices, "devices", "list Vulkan devices with their limits", run_devices);
