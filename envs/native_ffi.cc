// The native backend's physics as XLA FFI calls: MuJoCo's C batch API (mjbatch.h) stepped
// from inside the compiled program, with no Python and no GIL. envs/native_ffi.py builds this
// file and registers its handlers; envs/native.py calls them.
//
// A model is registered once per process (ppo_register_model) under a key of its contents, and
// the handlers name it by that key, so a compiled program holds no pointer and may be cached
// across processes. Batches are pooled per (model, size, threads, outputs); each call leases one.

#include <mujoco/mjbatch.h>
#include <mujoco/mujoco.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <tuple>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Registry {
  std::mutex mu;
  std::map<int64_t, mjModel*> models;  // copies, kept for the process's life
  using Key = std::tuple<int64_t, int64_t, int32_t, int32_t, std::string>;
  std::map<Key, std::vector<mjBatch*>> free;
};

Registry& registry() {
  static Registry* r = new Registry();  // never destroyed: handlers may run at exit
  return *r;
}

const char kUnregistered[] = "model not registered in this process (build the task's native physics first)";

// The registered copy of the model of key model, or nullptr.
const mjModel* find_model(int64_t model) {
  Registry& r = registry();
  std::lock_guard<std::mutex> lock(r.mu);
  auto found = r.models.find(model);
  return found == r.models.end() ? nullptr : found->second;
}

std::vector<std::string> split_fields(std::string_view fields) {
  std::vector<std::string> out;
  size_t start = 0;
  while (start < fields.size()) {
    size_t end = fields.find(',', start);
    if (end == std::string_view::npos) end = fields.size();
    if (end > start) out.emplace_back(fields.substr(start, end - start));
    start = end + 1;
  }
  return out;
}

// One batch, leased for one call and returned to the pool after it.
class Lease {
 public:
  // m: the registered model of key model (find_model).
  Lease(const mjModel* m, int64_t model, int64_t nsim, int32_t nthread, int32_t persistent, std::string_view fields)
      : key_(model, nsim, nthread, persistent, std::string(fields)) {
    Registry& r = registry();
    {
      std::lock_guard<std::mutex> lock(r.mu);
      auto& free = r.free[key_];
      if (!free.empty()) {
        batch_ = free.back();
        free.pop_back();
        return;
      }
    }
    mjBatchConfig config;
    mjb_defaultConfig(&config);
    config.nthread = nthread;
    config.persistent = persistent ? 1 : 0;
    char err[1000] = "";
    batch_ = mjb_makeBatch(m, static_cast<int>(nsim), &config, err, sizeof(err));
    if (!batch_) {
      error_ = std::string("mjb_makeBatch failed: ") + err;
      return;
    }
    for (const std::string& f : split_fields(fields)) {  // registered before the first call
      int elemsize = 0;
      if (!mjb_output(batch_, f.c_str(), nullptr, &elemsize) || elemsize != sizeof(mjtNum)) {
        error_ = "mjData field " + f + " is not an mjtNum output of the batch";
        mjb_deleteBatch(batch_);
        batch_ = nullptr;
        return;
      }
    }
  }
  ~Lease() {
    if (!batch_) return;
    Registry& r = registry();
    std::lock_guard<std::mutex> lock(r.mu);
    r.free[key_].push_back(batch_);
  }
  mjBatch* get() const { return batch_; }
  const std::string& error() const { return error_; }

 private:
  Registry::Key key_;
  mjBatch* batch_ = nullptr;
  std::string error_;
};

// Copies each output field of every simulation into its result (nsim x size mjtNum each).
ffi::Error copy_outputs(mjBatch* b, const std::vector<std::string>& fields, ffi::RemainingRets& rets) {
  size_t i = 0;
  for (const std::string& f : fields) {
    int size = 0;
    void* src = mjb_output(b, f.c_str(), &size, nullptr);
    auto out = rets.get<ffi::AnyBuffer>(i++);
    if (!out.has_value()) return ffi::Error::InvalidArgument("missing result for field " + f);
    size_t bytes = static_cast<size_t>(mjb_nsim(b)) * size * sizeof(mjtNum);
    if ((*out)->size_bytes() != bytes) return ffi::Error::InvalidArgument("wrong result size for field " + f);
    std::memcpy((*out)->untyped_data(), src, bytes);
  }
  return ffi::Error::Success();
}

struct RneArg {
  mjtNum* out;
  int size;
};

void rne_post(const mjModel* m, mjData* d, int sim, void* arg) {
  auto* a = static_cast<RneArg*>(arg);
  mj_rnePostConstraint(m, d);
  std::memcpy(a->out + static_cast<size_t>(sim) * a->size, d->cfrc_ext, a->size * sizeof(mjtNum));
}

// cfrc_ext of every simulation after its last call (mj_rnePostConstraint on its own mjData).
ffi::Error copy_cfrc_ext(mjBatch* b, ffi::RemainingRets& rets, size_t index) {
  auto out = rets.get<ffi::AnyBuffer>(index);
  if (!out.has_value()) return ffi::Error::InvalidArgument("missing result for cfrc_ext");
  RneArg arg{static_cast<mjtNum*>((*out)->untyped_data()), 6 * mjb_model(b)->nbody};
  if ((*out)->size_bytes() != static_cast<size_t>(mjb_nsim(b)) * arg.size * sizeof(mjtNum)) {
    return ffi::Error::InvalidArgument("wrong result size for cfrc_ext");
  }
  mjb_apply(b, nullptr, 0, rne_post, &arg, 0);
  return ffi::Error::Success();
}

int64_t sims_of(const ffi::AnyBuffer& rows, int64_t row_size) {
  return static_cast<int64_t>(rows.size_bytes() / sizeof(mjtNum)) / row_size;
}

const int kBadWarnings[] = {mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC};

// Nanoseconds spent in mjb_step by the step handler, for scripts/native_call_cost.py.
std::atomic<int64_t> physics_ns{0};

// One env step of every simulation: state rows in, ctrl = action, nstep substeps; results: the
// new rows, whether each failed (an error, or MuJoCo reset it), then the outputs, then cfrc_ext.
ffi::Error step_impl(ffi::AnyBuffer rows_in, ffi::Buffer<ffi::F32> action, ffi::Result<ffi::AnyBuffer> rows_out,
                     ffi::Result<ffi::Buffer<ffi::PRED>> failed, ffi::RemainingRets rest, int64_t model,
                     int32_t nthread, int32_t persistent, int32_t nstep, std::string_view fields, int32_t rne) {
  const mjModel* m = find_model(model);
  if (!m) return ffi::Error::InvalidArgument(kUnregistered);
  int nstate = mj_stateSize(m, mjSTATE_INTEGRATION);
  int64_t n = sims_of(rows_in, nstate);
  if (n == 0) return ffi::Error::Success();
  if (static_cast<int64_t>(action.element_count()) != n * m->nu) {
    return ffi::Error::InvalidArgument("action size does not match the state rows");
  }
  Lease lease(m, model, n, nthread, persistent, fields);
  if (!lease.get()) return ffi::Error::Internal(lease.error());
  mjBatch* b = lease.get();
  mjtNum* state = mjb_state(b);
  std::memcpy(state, rows_in.untyped_data(), static_cast<size_t>(n) * nstate * sizeof(mjtNum));
  mjtNum* ctrl = mjb_stateComponent(b, mjSTATE_CTRL, nullptr);
  const float* a = action.typed_data();
  for (int64_t i = 0; i < n; i++) {
    for (int j = 0; j < m->nu; j++) ctrl[i * nstate + j] = a[i * m->nu + j];
  }
  mjWarningStat* warning = mjb_warning(b);
  for (int64_t i = 0; i < n; i++) {
    for (int w : kBadWarnings) warning[i * mjNWARNING + w].number = 0;
  }
  auto start = std::chrono::steady_clock::now();
  mjb_step(b, nullptr, 0, nstep, mjSTAGE_NONE);
  physics_ns += std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - start).count();
  const int* status = mjb_status(b);
  bool* bad = failed->typed_data();
  for (int64_t i = 0; i < n; i++) {
    bool reset = false;
    for (int w : kBadWarnings) reset |= warning[i * mjNWARNING + w].number != 0;
    bad[i] = status[i] != 0 || reset;
  }
  std::memcpy(rows_out->untyped_data(), state, static_cast<size_t>(n) * nstate * sizeof(mjtNum));
  std::vector<std::string> names = split_fields(fields);
  if (ffi::Error e = copy_outputs(b, names, rest); e.failure()) return e;
  if (rne) return copy_cfrc_ext(b, rest, names.size());
  return ffi::Error::Success();
}

// Gymnasium's reset at (qpos, qvel) of every simulation: mj_resetData, set them, mj_forward;
// results: the rows, then the outputs.
ffi::Error reset_impl(ffi::Buffer<ffi::F32> qpos, ffi::Buffer<ffi::F32> qvel, ffi::Result<ffi::AnyBuffer> rows_out,
                      ffi::RemainingRets rest, int64_t model, int32_t nthread, int32_t persistent,
                      std::string_view fields) {
  const mjModel* m = find_model(model);
  if (!m) return ffi::Error::InvalidArgument(kUnregistered);
  int nstate = mj_stateSize(m, mjSTATE_INTEGRATION);
  int64_t n = static_cast<int64_t>(qpos.element_count()) / m->nq;
  if (n == 0) return ffi::Error::Success();
  Lease lease(m, model, n, nthread, persistent, fields);
  if (!lease.get()) return ffi::Error::Internal(lease.error());
  mjBatch* b = lease.get();
  mjb_reset(b, nullptr, 0, nullptr, mjSTAGE_NONE);
  mjtNum* q = mjb_stateComponent(b, mjSTATE_QPOS, nullptr);
  mjtNum* v = mjb_stateComponent(b, mjSTATE_QVEL, nullptr);
  const float* qp = qpos.typed_data();
  const float* qv = qvel.typed_data();
  for (int64_t i = 0; i < n; i++) {
    for (int j = 0; j < m->nq; j++) q[i * nstate + j] = qp[i * m->nq + j];
    for (int j = 0; j < m->nv; j++) v[i * nstate + j] = qv[i * m->nv + j];
  }
  mjb_forward(b, nullptr, 0, mjSTAGE_ACC);
  std::memcpy(rows_out->untyped_data(), mjb_state(b), static_cast<size_t>(n) * nstate * sizeof(mjtNum));
  return copy_outputs(b, split_fields(fields), rest);
}

// Its input, copied: an opaque step XLA cannot fuse through (so that a product feeding a sum
// stays rounded, as numpy computes it, and is not contracted into a fused multiply-add).
ffi::Error identity_impl(ffi::AnyBuffer in, ffi::Result<ffi::AnyBuffer> out) {
  std::memcpy(out->untyped_data(), in.untyped_data(), in.size_bytes());
  return ffi::Error::Success();
}

uint64_t fnv1a(const unsigned char* data, size_t size, uint64_t h) {
  for (size_t i = 0; i < size; i++) {
    h ^= data[i];
    h *= 1099511628211ULL;
  }
  return h;
}

}  // namespace

extern "C" {

// Registers a copy of m for the handlers; returns its key (a hash of the model's binary form), or
// 0 if it cannot be saved.
int64_t ppo_register_model(const mjModel* m) {
  int size = mj_sizeModel(m);
  std::vector<unsigned char> buffer(size);
  mj_saveModel(m, nullptr, buffer.data(), size);
  int64_t key = static_cast<int64_t>(fnv1a(buffer.data(), buffer.size(), 14695981039346656037ULL) >> 1);
  if (key == 0) key = 1;
  Registry& r = registry();
  std::lock_guard<std::mutex> lock(r.mu);
  if (!r.models.count(key)) r.models[key] = mj_copyModel(nullptr, m);
  return key;
}

// Nanoseconds the step handler has spent in mjb_step so far in this process.
int64_t ppo_physics_ns() { return physics_ns.load(); }

}  // extern "C"

XLA_FFI_DEFINE_HANDLER_SYMBOL(PpoNativeStep, step_impl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .RemainingRets()
                                  .Attr<int64_t>("model")
                                  .Attr<int32_t>("nthread")
                                  .Attr<int32_t>("persistent")
                                  .Attr<int32_t>("nstep")
                                  .Attr<std::string_view>("fields")
                                  .Attr<int32_t>("rne"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(PpoNativeReset, reset_impl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::AnyBuffer>()
                                  .RemainingRets()
                                  .Attr<int64_t>("model")
                                  .Attr<int32_t>("nthread")
                                  .Attr<int32_t>("persistent")
                                  .Attr<std::string_view>("fields"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(PpoIdentity, identity_impl,
                              ffi::Ffi::Bind().Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>());
