// One training step of the moving target with a tabular multi-robot TD update, in one pass.
//
// The hand-written twin of `Trainer.joint_step` for the configurations that
// dcm_torchrl/native/step.py accepts (docs/performance.md, "native step"). It is a
// re-statement of the package's tensor code, not a new algorithm: every operation below is
// the float32 / integer operation that eager torch performs, in the same order, so that the
// eager step is its tested reference (tests/test_native.py compares them bit for bit). What
// depends only on a table row (the policy's partial sums, max_a Q) is computed by torch on the
// table's rows before the call and read here, so the exploration formula lives in one place.
//
// Layout of a step:
//   1. per environment, the threads splitting B (OpenMP): act (inverse CDF from the row's
//      partial sums), move the robots, grab, move the target, the TD error of every robot
//      (counting each entry's samples), episode metrics, then restart it if done;
//   2. the mean rule, the threads splitting the robots: add alpha * delta / count to each
//      sample's entry, in sample order (the order that makes each entry's float sum the one
//      ATen's index_add_ makes);
//   3. per sample: dQ and its share into the metrics.
//
// Built at first use by dcm_torchrl/native/build.py with -ffp-contract=off (no fused
// multiply-add: eager torch rounds every product) and no fast-math.

#include <algorithm>
#include <cmath>
#include <cstdint>

#include <omp.h>

namespace {

constexpr uint32_t GOLDEN = 0x9E3779B9u;

inline uint32_t mix32(uint32_t x) {  // lowbias32, as dcm_torchrl.rng.mix32
  x ^= x >> 16;
  x *= 0x7FEB352Du;
  x ^= x >> 15;
  x *= 0x846CA68Bu;
  x ^= x >> 16;
  return x;
}

// CounterRNG.bits for one element: mix32((key ^ salt) + element * GOLDEN), 32-bit wrap.
inline uint32_t bits(int64_t key, uint32_t salt, uint32_t element) {
  return mix32((static_cast<uint32_t>(key) ^ salt) + element * GOLDEN);
}

inline int64_t below(uint32_t b, int64_t high) {  // CounterRNG.randint: (bits * high) >> 32
  return static_cast<int64_t>((static_cast<uint64_t>(b) * static_cast<uint64_t>(high)) >> 32);
}

inline float uniform(uint32_t b) {  // CounterRNG.uniform: ((bits >> 8) + 0.5) / 2^24 in float32
  float top = static_cast<float>(b >> 8);
  return (top + 0.5f) * (1.0f / 16777216.0f);
}

}  // namespace

// The step's tensors and numbers, filled by dcm_torchrl/native/step.py (its _Step mirrors it).
struct Step {
  // sizes
  int64_t B, n, A, E, S, C, K, target_choices, max_steps;
  // environment state, updated in place
  int64_t* cell;         // [B, n] flat cells, row * G + col
  int64_t* target_cell;  // [B]
  bool* waiting;        // [B, n] holds the target
  int64_t* step_count;  // [B]
  int64_t* obs;         // [B, n] the cached observation of the current state
  // the environment's tables (built by its own code)
  const int64_t* next_cell;          // [2 C K] grid.MoveLookup
  const float* move_reward;          // [2 C K]
  const int64_t* observation_table;  // [2 C C] by (holding, target's cell, robot's cell)
  float grab_reward;
  int64_t target_moves;
  // random streams: keys [B], salts of (counter, stream) made on the host
  const int64_t* env_keys;
  const int64_t* policy_keys;
  uint32_t move_salt, spawn_salt, policy_salt;
  // the learner
  float* q;            // [R n S A]
  // The partial sums of the policy's weights: of every table row [R n S, A], or (cum_per_sample)
  // of each sample's row [B n, A] when the table has more rows than the batch has samples.
  const float* cum;
  int64_t cum_per_sample;
  const float* vmax;   // [R n S] max_a Q of every row; null: taken from the row here
  // [count_slots, R n S A] scratch, zero on entry and on exit: each thread of the environment
  // loop counts its samples' entries in a slot of its own (sums of ones, exact in any order).
  float* counts;
  int64_t count_slots;
  float mix_a, mix_b;  // f = a I + b 11^T
  int64_t mix_kind;    // exchangeable_mix's branch: 1: x, 2: a x, 3: b sum, 4: a x + b sum
  int64_t waiting_mode;  // objectives.common.WAITING_MODES: 0 frozen, 1 excluded, 2 learn
  float waiting_reward, gamma, alpha, scale;
  int64_t has_scale;
  // per-sample scratch [B n]
  // Each sample's entry, TD error and weight (1: updated); narrow, because a step is bound by
  // memory traffic. Its entry's value before the step: from the copy of the whole table taken
  // before the step (q_before, when the table is small) or per sample (q_old).
  int32_t* index;
  float* delta;
  uint8_t* weight;
  float *q_old, *q_before;
  // metrics (TrainingMetrics' accumulators)
  float* ret;           // [B, n]
  float* length;        // [B]
  float* episode_sums;  // [B, 4]
  float* dq;            // [3, B, n]: the "all" group's rows, each B n apart (dq_stride)
  int64_t dq_stride;
};

static inline float mix_value(const Step& s, const float* x, int64_t i, float sum) {
  switch (s.mix_kind) {
    case 1: return x[i];
    case 2: return s.mix_a * x[i];
    case 3: return s.mix_b * sum;
    default: return s.mix_a * x[i] + s.mix_b * sum;
  }
}

static inline float row_max(const float* x, int64_t A) {  // amax: NaN if any is NaN
  float best = x[0];
  for (int64_t k = 1; k < A; ++k)
    if (x[k] > best || std::isnan(x[k])) best = std::isnan(best) ? best : x[k];
  return best;
}

// sum(-1) left to right: ATen's order for the robot counts step.py accepts (it checks).
static inline float row_sum(const float* x, int64_t n) {
  float total = x[0];
  for (int64_t j = 1; j < n; ++j) total += x[j];
  return total;
}

// TrainingMetrics.record's second half: a sample's dQ and share.
static inline void add_update_stats(const Step& s, int64_t k, float share, float change) {
  const float weighted = share * change;
  s.dq[k] += weighted;
  s.dq[s.dq_stride + k] += std::fabs(weighted);
  s.dq[2 * s.dq_stride + k] += share;
}

// MovingTargetEnv._observe: the env's own table at (holding, target's cell, robot's cell).
static inline int64_t observe(const Step& s, bool holding, int64_t target, int64_t robot) {
  return s.observation_table[((holding ? s.C : 0) + target) * s.C + robot];
}

// One environment's step; N > 0: the team size known at compile time (its loops unrolled).
template <int64_t N>
static void step_env(const Step& s, int64_t b, float* counts) {
  const int64_t n = N > 0 ? N : s.n, A = s.A, K = s.K, C = s.C;
  const int64_t run_row = (b / s.E) * n * s.S;  // first table row of this env's run
  int64_t* pos = s.cell + b * n;
  int64_t* tgt = s.target_cell + b;
  bool* hold = s.waiting + b * n;
  int64_t* ob = s.obs + b * n;
  float reward[64], value[64], acted[64];
  int64_t action[64];
  bool was_holding[64], grabbed[64];

  // 1. act: the inverse CDF of the row's partial sums at one uniform per robot.
  for (int64_t i = 0; i < n; ++i) {
    const float* c = s.cum + (s.cum_per_sample ? b * n + i : run_row + i * s.S + ob[i]) * A;
    const float x = uniform(bits(s.policy_keys[b], s.policy_salt, static_cast<uint32_t>(i))) * c[A - 1];
    int64_t a = 0;
    for (int64_t k = 0; k < A - 1; ++k) a += c[k] <= x;
    action[i] = a;
  }
  // 2. searching robots move (the lookup's frozen half keeps holders in place, reward 0).
  const int64_t target_cell = *tgt;
  bool any_holding = false;
  for (int64_t i = 0; i < n; ++i) {
    was_holding[i] = hold[i];
    const int64_t key = pos[i] * K + action[i] + (hold[i] ? C * K : 0);
    pos[i] = s.next_cell[key];
    reward[i] = s.move_reward[key];
    grabbed[i] = pos[i] == target_cell && !hold[i];
    hold[i] = hold[i] || grabbed[i];
    any_holding = any_holding || hold[i];
  }
  // 3. an unheld target moves; robots on its new cell grab it.
  if (s.target_moves) {
    const int64_t move = below(bits(s.env_keys[b], s.move_salt, 0), s.target_choices);
    const int64_t key = *tgt * K + move + (any_holding ? C * K : 0);
    const int64_t new_cell = *tgt = s.next_cell[key];
    for (int64_t i = 0; i < n; ++i) {
      const bool caught = pos[i] == new_cell && !hold[i];
      grabbed[i] = grabbed[i] || caught;
      hold[i] = hold[i] || caught;
    }
  }
  bool terminated = true;
  for (int64_t i = 0; i < n; ++i) {
    reward[i] = reward[i] + s.grab_reward * (grabbed[i] ? 1.0f : 0.0f);  // as torch: inf * 0 = NaN
    terminated = terminated && hold[i];
  }
  const int64_t steps = s.step_count[b] + 1;
  s.step_count[b] = steps;
  const bool truncated = steps >= s.max_steps && !terminated;

  // 4. the TD error of every robot: y_i = R_i + gamma (1 - term) sum_j f(i, j) V_j(s'_j).
  int64_t next_ob[64];
  for (int64_t i = 0; i < n; ++i) {
    next_ob[i] = observe(s, hold[i], *tgt, pos[i]);
    const int64_t row = run_row + i * s.S + next_ob[i];
    value[i] = s.vmax ? s.vmax[row] : row_max(s.q + row * A, A);
  }
  const float discount = s.gamma * (terminated ? 0.0f : 1.0f);
  float fv[64];
  if (s.waiting_mode == 1) {  // excluded: row i of f renormalised over the robots that acted
    float weighted[64];
    for (int64_t i = 0; i < n; ++i) {
      acted[i] = was_holding[i] ? 0.0f : 1.0f;
      weighted[i] = acted[i] * value[i];
    }
    const float sum_v = row_sum(weighted, n), sum_a = row_sum(acted, n);
    for (int64_t i = 0; i < n; ++i) {
      float denominator = mix_value(s, acted, i, sum_a);
      if (denominator < 1.17549435e-38f) denominator = 1.17549435e-38f;  // clamp_min(tiny)
      fv[i] = mix_value(s, weighted, i, sum_v) / denominator;
    }
  } else {
    const float sum_v = row_sum(value, n);
    for (int64_t i = 0; i < n; ++i) fv[i] = mix_value(s, value, i, sum_v);
  }
  for (int64_t i = 0; i < n; ++i) {
    const int64_t sample = b * n + i;
    float r = reward[i];
    bool update = !was_holding[i];
    if (s.waiting_mode == 2) {  // learn: waiting robots too, with the waiting reward
      if (was_holding[i]) r = s.waiting_reward;
      update = true;
    }
    const int64_t entry = (run_row + i * s.S + ob[i]) * A + action[i];
    const float q_taken = s.q[entry];
    float d = (r + discount * fv[i]) - q_taken;
    if (s.has_scale) d = d * s.scale;
    const float weight = update ? 1.0f : 0.0f;
    if (s.E == 1) {  // one env per run: no other sample hits this entry (the store of _step_unique)
      const float updated = q_taken + (s.alpha * d) * weight;
      s.q[entry] = updated;
      add_update_stats(s, sample, weight, updated - q_taken);
      continue;
    }
    counts[entry] += weight;
    s.index[sample] = static_cast<int32_t>(entry);
    if (s.q_before == nullptr) s.q_old[sample] = q_taken;
    s.delta[sample] = d;
    s.weight[sample] = update;
  }

  // 5. episode metrics (TrainingMetrics.record's first half).
  float* ret = s.ret + b * n;
  for (int64_t i = 0; i < n; ++i) ret[i] += reward[i];
  s.length[b] += 1.0f;
  const bool done = terminated || truncated;
  const float done_f = done ? 1.0f : 0.0f, keep = done ? 0.0f : 1.0f;
  float* sums = s.episode_sums + b * 4;
  const float mean_return = row_sum(ret, n) / static_cast<float>(n);
  sums[0] += terminated ? 1.0f : 0.0f;
  sums[1] += done_f;
  sums[2] += mean_return * done_f;
  sums[3] += s.length[b] * done_f;
  for (int64_t i = 0; i < n; ++i) ret[i] *= keep;
  s.length[b] *= keep;

  // 6. restart a finished environment (its _spawn: target uniform, robots on other cells).
  if (done) {
    const int64_t t = below(bits(s.env_keys[b], s.spawn_salt, 0), C);
    *tgt = t;
    for (int64_t i = 0; i < n; ++i) {
      int64_t r = below(bits(s.env_keys[b], s.spawn_salt, static_cast<uint32_t>(i + 1)), C - 1);
      r += r >= t;
      pos[i] = r;
      hold[i] = false;
      next_ob[i] = observe(s, false, t, r);
    }
    s.step_count[b] = 0;
  }
  for (int64_t i = 0; i < n; ++i) ob[i] = next_ob[i];
}

static inline int64_t table_entries(const Step& s) { return (s.B / s.E) * s.n * s.S * s.A; }

template <int64_t N>
static void for_each_env(const Step& s) {
  // At most one thread per count slot (torch.set_num_threads may have raised the count since).
  const int threads = static_cast<int>(std::min<int64_t>(s.count_slots, omp_get_max_threads()));
#pragma omp parallel num_threads(threads)
  {
    float* counts = s.counts + omp_get_thread_num() * table_entries(s);
#pragma omp for schedule(static)
    for (int64_t b = 0; b < s.B; ++b) step_env<N>(s, b, counts);
  }
}

// The mean rule (TabularQUpdate._scatter_mean): each entry moves by alpha times the mean TD
// error of its samples. Every entry's sums are taken in sample order, as ATen's index_add_
// takes them. A robot's entries are its own block of the table, hit only by its own samples
// (k = b n + i), so the threads split the robots: each walks the environments in order for
// its robots, and no two threads touch one entry (or one cache line of the table).
static inline float entry_count(const Step& s, int64_t e) {  // clamp_min(count, 1)
  float count = 0.0f;
  for (int64_t slot = 0; slot < s.count_slots; ++slot) count += s.counts[slot * table_entries(s) + e];
  return count < 1.0f ? 1.0f : count;
}

// A small table (the scratch of every slot is less work than the samples): each entry's
// 1 / count once, into slot 0, instead of a division per sample.
static inline bool small_table(const Step& s) {
  return table_entries(s) * s.count_slots <= 8 * s.B * s.n;
}

// weight / clamp_min(count, 1): with a small table, 1 / count (slot 0, see above) or 0 / count,
// which is 0: the same numbers as the division.
static inline float share_of(const Step& s, int64_t k, bool small) {
  const int64_t e = s.index[k];
  if (small) return s.weight[k] ? s.counts[e] : 0.0f;
  return (s.weight[k] ? 1.0f : 0.0f) / entry_count(s, e);
}

// The robots [first, last) of this thread, when the threads split the robots.
#define FOR_THIS_THREADS_ROBOTS(first, last)                                         \
  const int64_t threads = omp_get_num_threads(), thread = omp_get_thread_num();     \
  const int64_t first = s.n * thread / threads, last = s.n * (thread + 1) / threads

static void scatter_mean(const Step& s, bool small) {
  const int64_t n = s.n;
#pragma omp parallel
  {
    if (small) {
#pragma omp for schedule(static)
      for (int64_t e = 0; e < table_entries(s); ++e) s.counts[e] = 1.0f / entry_count(s, e);
    }  // (the loop's barrier: every 1 / count is written before any is read)
    FOR_THIS_THREADS_ROBOTS(first, last);
    for (int64_t b = 0; b < s.B; ++b)
      for (int64_t i = first; i < last; ++i) {
        const int64_t k = b * n + i;
        s.q[s.index[k]] += (s.alpha * s.delta[k]) * share_of(s, k, small);
      }
  }
}

extern "C" {

// The largest n the per-environment buffers above hold.
int64_t dcm_native_max_robots() { return 64; }

// How many threads an OpenMP region starts here (the slots of the count scratch).
int64_t dcm_native_threads() { return omp_get_max_threads(); }

void dcm_native_moving_target_step(const Step* step) {
  const Step& s = *step;
  switch (s.n) {  // the common team sizes, unrolled
    case 2: for_each_env<2>(s); break;
    case 4: for_each_env<4>(s); break;
    case 8: for_each_env<8>(s); break;
    default: for_each_env<0>(s);
  }
  if (s.E == 1) return;  // each run's one env updated its own entries in place
  const bool small = small_table(s);
  scatter_mean(s, small);
  const int64_t N = s.B * s.n, entries = table_entries(s);
#pragma omp parallel
  {
#pragma omp for schedule(static)
    for (int64_t k = 0; k < N; ++k) {
      const float old = s.q_before ? s.q_before[s.index[k]] : s.q_old[k];
      add_update_stats(s, k, share_of(s, k, small), s.q[s.index[k]] - old);
    }
    // The scratch back to zero: all of it when that is less work than the samples' entries,
    // else those entries, each thread its robots'.
    if (small) {
#pragma omp for schedule(static)
      for (int64_t e = 0; e < entries * s.count_slots; ++e) s.counts[e] = 0.0f;
    } else {
      FOR_THIS_THREADS_ROBOTS(first, last);
      for (int64_t b = 0; b < s.B; ++b)
        for (int64_t i = first; i < last; ++i)
          for (int64_t slot = 0; slot < s.count_slots; ++slot)
            s.counts[slot * entries + s.index[b * s.n + i]] = 0.0f;
    }
  }
}

}  // extern "C"
