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
// Each part has three walks: robot by robot (any CPU, any configuration the Python side
// accepts), and sixteen (AVX-512) or eight (AVX2) samples at a time where the CPU has them
// and the configuration is the common one (a shared table; vector_walk.h). A step is bound by
// instructions, not by memory, so the vector walks are 1.6-2.2x as fast; all give the same
// bits, and the tests train each against the eager step.
//
// Built at first use by dcm_torchrl/native/build.py with -ffp-contract=off (no fused
// multiply-add: eager torch rounds every product) and no fast-math.

#include <algorithm>
#include <cmath>
#include <cstdint>

#include <omp.h>
#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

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
  // int32 copies (values under 2^31): half the cache lines of the env's int64 tables
  const int32_t* next_cell;          // [2 C K] grid.MoveLookup
  const float* move_reward;          // [2 C K]
  const int32_t* observation_table;  // [2 C C] by (holding, target's cell, robot's cell)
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
  int64_t simd;  // the widest vectors allowed, in bits: 512, 256, or 0 (robot by robot)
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

// What both walks do once per environment (step_env and step_vector).

// The target's new cell (MovingTargetEnv: one of the moves, frozen while anyone holds it).
static inline int64_t moved_target(const Step& s, int64_t b, int64_t target, bool any_holding) {
  const int64_t move = below(bits(s.env_keys[b], s.move_salt, 0), s.target_choices);
  return s.next_cell[target * s.K + move + (any_holding ? s.C * s.K : 0)];
}

// TrainingMetrics.record's episode sums of environment b, and its length (reset if done).
static inline void record_episode(const Step& s, int64_t b, float mean_return, bool terminated, bool done) {
  const float done_f = done ? 1.0f : 0.0f, length = s.length[b] + 1.0f;
  float* sums = s.episode_sums + b * 4;
  sums[0] += terminated ? 1.0f : 0.0f;
  sums[1] += done_f;
  sums[2] += mean_return * done_f;
  sums[3] += length * done_f;
  s.length[b] = length * (done ? 0.0f : 1.0f);
}

// A finished environment's restart (its _spawn: target uniform, robots on other cells), into
// its n robots' cells, holds and observations.
static inline void restart(const Step& s, int64_t b, int64_t n, int64_t* cell, bool* hold, int64_t* ob) {
  const int64_t t = below(bits(s.env_keys[b], s.spawn_salt, 0), s.C);
  s.target_cell[b] = t;
  for (int64_t i = 0; i < n; ++i) {
    int64_t r = below(bits(s.env_keys[b], s.spawn_salt, static_cast<uint32_t>(i + 1)), s.C - 1);
    r += r >= t;
    cell[i] = r;
    hold[i] = false;
    ob[i] = observe(s, false, t, r);
  }
  s.step_count[b] = 0;
}

static inline int64_t table_entries(const Step& s) { return (s.B / s.E) * s.n * s.S * s.A; }

// The environment loop's threads: at most one per count slot (torch.set_num_threads may have
// raised the count since the slots were made).
static inline int loop_threads(const Step& s) {
  return static_cast<int>(std::min<int64_t>(s.count_slots, omp_get_max_threads()));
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
    const int64_t new_cell = *tgt = moved_target(s, b, *tgt, any_holding);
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
  const bool done = terminated || truncated;
  record_episode(s, b, row_sum(ret, n) / static_cast<float>(n), terminated, done);
  const float keep = done ? 0.0f : 1.0f;
  for (int64_t i = 0; i < n; ++i) ret[i] *= keep;

  // 6. restart a finished environment.
  if (done) restart(s, b, n, pos, hold, next_ob);
  for (int64_t i = 0; i < n; ++i) ob[i] = next_ob[i];
}

template <int64_t N>
static void for_each_env(const Step& s) {
#pragma omp parallel num_threads(loop_threads(s))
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

// Sample k's addition to its entry: alpha * delta times its share (the mean rule's term).
static inline void add_to_entry(const Step& s, int64_t k, bool small) {
  s.q[s.index[k]] += (s.alpha * s.delta[k]) * share_of(s, k, small);
}

// The robots [first, last) of this thread, when the threads split the robots.
#define FOR_THIS_THREADS_ROBOTS(first, last)                                         \
  const int64_t threads = omp_get_num_threads(), thread = omp_get_thread_num();     \
  const int64_t first = s.n * thread / threads, last = s.n * (thread + 1) / threads

// ---------------------------------------------------------------------------------------------
// The vector walks (vector_walk.h): the same step W::L samples at a time, written once and
// compiled for AVX-512 (16 lanes) and AVX2 (8 lanes) by target attributes, whatever the
// build's flags; each is taken only on a CPU that has it (vector_width). They cover the
// shared table (E > 1) with per-row partial sums and max_a Q, and N in {2, 4, 8}
// (vector_applies); everything else walks robot by robot.
#if defined(__x86_64__) && defined(__GNUC__)
#define DCM_VECTORS 1

namespace avx512 {
#define DCM_TARGET __attribute__((target("avx512f,avx512bw,avx512cd,avx512dq,avx512vl")))

// AVX-512's operations for vector_walk.h: 16 lanes of int32 / float32, masks in k registers.
struct W {
  static constexpr int L = 16;
  using I = __m512i;
  using F = __m512;
  DCM_TARGET static I iota() { return _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15); }
  DCM_TARGET static I set1(int32_t x) { return _mm512_set1_epi32(x); }
  DCM_TARGET static F set1f(float x) { return _mm512_set1_ps(x); }
  DCM_TARGET static I add(I a, I b) { return _mm512_add_epi32(a, b); }
  DCM_TARGET static I sub(I a, I b) { return _mm512_sub_epi32(a, b); }
  DCM_TARGET static I mul(I a, I b) { return _mm512_mullo_epi32(a, b); }
  DCM_TARGET static I bit_and(I a, I b) { return _mm512_and_si512(a, b); }
  DCM_TARGET static I bit_xor(I a, I b) { return _mm512_xor_si512(a, b); }
  template <int BITS>
  DCM_TARGET static I shift_right(I a) { return _mm512_srli_epi32(a, BITS); }
  DCM_TARGET static F add(F a, F b) { return _mm512_add_ps(a, b); }
  DCM_TARGET static F sub(F a, F b) { return _mm512_sub_ps(a, b); }
  DCM_TARGET static F mul(F a, F b) { return _mm512_mul_ps(a, b); }
  DCM_TARGET static F div(F a, F b) { return _mm512_div_ps(a, b); }
  DCM_TARGET static F abs(F a) { return _mm512_abs_ps(a); }
  DCM_TARGET static F to_float(I a) { return _mm512_cvtepi32_ps(a); }
  DCM_TARGET static F permute(F x, I index) { return _mm512_permutexvar_ps(index, x); }
  DCM_TARGET static I gather(const int32_t* base, I index) { return _mm512_i32gather_epi32(index, base, 4); }
  DCM_TARGET static F gather(const float* base, I index) { return _mm512_i32gather_ps(index, base, 4); }
  DCM_TARGET static F gather_where(const float* base, I index, uint32_t m) {  // 0 elsewhere
    return _mm512_mask_i32gather_ps(_mm512_setzero_ps(), static_cast<__mmask16>(m), index, base, 4);
  }
  DCM_TARGET static uint32_t less_equal(F a, F b) { return _mm512_cmp_ps_mask(a, b, _CMP_LE_OQ); }
  DCM_TARGET static uint32_t less(F a, F b) { return _mm512_cmp_ps_mask(a, b, _CMP_LT_OQ); }
  DCM_TARGET static uint32_t equal(I a, I b) { return _mm512_cmpeq_epi32_mask(a, b); }
  DCM_TARGET static I add_where(I a, uint32_t m, I b) { return _mm512_mask_add_epi32(a, static_cast<__mmask16>(m), a, b); }
  DCM_TARGET static I set_where(I a, uint32_t m, int32_t x) { return _mm512_mask_set1_epi32(a, static_cast<__mmask16>(m), x); }
  DCM_TARGET static F select(uint32_t m, F yes, F no) { return _mm512_mask_blend_ps(static_cast<__mmask16>(m), no, yes); }
  DCM_TARGET static F pick(uint32_t m, float yes, float no) { return select(m, set1f(yes), set1f(no)); }
  DCM_TARGET static I load(const int32_t* p) { return _mm512_loadu_si512(p); }
  DCM_TARGET static F load(const float* p) { return _mm512_loadu_ps(p); }
  DCM_TARGET static void store(int32_t* p, I x) { _mm512_storeu_si512(p, x); }
  DCM_TARGET static void store(float* p, F x) { _mm512_storeu_ps(p, x); }
  DCM_TARGET static I load_i64(const int64_t* p) {  // 16 int64 -> 16 int32
    const __m256i lo = _mm512_cvtepi64_epi32(_mm512_loadu_si512(p));
    const __m256i hi = _mm512_cvtepi64_epi32(_mm512_loadu_si512(p + 8));
    return _mm512_inserti64x4(_mm512_castsi256_si512(lo), hi, 1);
  }
  DCM_TARGET static void store_i64(int64_t* p, I x) {
    _mm512_storeu_si512(p, _mm512_cvtepi32_epi64(_mm512_castsi512_si256(x)));
    _mm512_storeu_si512(p + 8, _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64(x, 1)));
  }
  DCM_TARGET static uint32_t load_bools(const void* p) {  // 16 bytes of 0 / 1
    const __m128i bytes = _mm_loadu_si128(static_cast<const __m128i*>(p));
    return _mm_test_epi8_mask(bytes, bytes);
  }
  DCM_TARGET static void store_bools(void* p, uint32_t m) {
    _mm_storeu_si128(static_cast<__m128i*>(p), _mm_maskz_mov_epi8(static_cast<__mmask16>(m), _mm_set1_epi8(1)));
  }
};

#include "vector_walk.h"

// The mean rule in vectors (a small table), for this thread's robots [first, last): each
// entry's additions stay in sample order, so a vector whose lanes of this thread name an
// entry twice (AVX-512's conflict detection) takes the scalar loop, lane by lane; the others
// gather, add and scatter. Returns where the scalar loop takes over.
DCM_TARGET static int64_t scatter_mean(const Step& s, int64_t first, int64_t last) {
  const int64_t n = s.n, N = s.B * s.n;
  uint32_t mine = 0;  // this thread's lanes: its robots' samples
  for (int lane = 0; lane < 16; ++lane)
    if (lane % n >= first && lane % n < last) mine |= 1u << lane;
  const __mmask16 own = static_cast<__mmask16>(mine);
  const __m512 alpha = _mm512_set1_ps(s.alpha);
  int64_t k = 0;
  for (; k + 16 <= N; k += 16) {
    const __m512i entry = _mm512_loadu_si512(s.index + k);
    const __m512i twice = _mm512_maskz_conflict_epi32(own, entry);  // earlier lanes, same entry
    if (_mm512_mask_test_epi32_mask(own, twice, twice)) {
      for (uint32_t m = mine; m; m &= m - 1) add_to_entry(s, k + __builtin_ctz(m), true);
      continue;
    }
    const __m512 share = W::gather_where(s.counts, entry, W::load_bools(s.weight + k) & mine);
    const __m512 q = W::gather_where(s.q, entry, mine);
    const __m512 step = _mm512_mul_ps(_mm512_mul_ps(alpha, _mm512_loadu_ps(s.delta + k)), share);
    _mm512_mask_i32scatter_ps(s.q, own, entry, _mm512_add_ps(q, step), 4);
  }
  return k;
}
#undef DCM_TARGET
}  // namespace avx512

namespace avx2 {
#define DCM_TARGET __attribute__((target("avx2")))

// AVX2's operations for vector_walk.h: 8 lanes; a mask is a vector of all-ones lanes here,
// turned from and into the walk's bit sets.
struct W {
  static constexpr int L = 8;
  using I = __m256i;
  using F = __m256;
  DCM_TARGET static I iota() { return _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7); }
  DCM_TARGET static I lanes(uint32_t m) {  // bit set -> all-ones lanes
    const __m256i bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    return _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(static_cast<int32_t>(m)), bit), bit);
  }
  DCM_TARGET static uint32_t bits(__m256 lanes) { return static_cast<uint32_t>(_mm256_movemask_ps(lanes)); }
  DCM_TARGET static I set1(int32_t x) { return _mm256_set1_epi32(x); }
  DCM_TARGET static F set1f(float x) { return _mm256_set1_ps(x); }
  DCM_TARGET static I add(I a, I b) { return _mm256_add_epi32(a, b); }
  DCM_TARGET static I sub(I a, I b) { return _mm256_sub_epi32(a, b); }
  DCM_TARGET static I mul(I a, I b) { return _mm256_mullo_epi32(a, b); }
  DCM_TARGET static I bit_and(I a, I b) { return _mm256_and_si256(a, b); }
  DCM_TARGET static I bit_xor(I a, I b) { return _mm256_xor_si256(a, b); }
  template <int BITS>
  DCM_TARGET static I shift_right(I a) { return _mm256_srli_epi32(a, BITS); }
  DCM_TARGET static F add(F a, F b) { return _mm256_add_ps(a, b); }
  DCM_TARGET static F sub(F a, F b) { return _mm256_sub_ps(a, b); }
  DCM_TARGET static F mul(F a, F b) { return _mm256_mul_ps(a, b); }
  DCM_TARGET static F div(F a, F b) { return _mm256_div_ps(a, b); }
  DCM_TARGET static F abs(F a) { return _mm256_and_ps(a, _mm256_castsi256_ps(_mm256_set1_epi32(0x7FFFFFFF))); }
  DCM_TARGET static F to_float(I a) { return _mm256_cvtepi32_ps(a); }
  DCM_TARGET static F permute(F x, I index) { return _mm256_permutevar8x32_ps(x, index); }
  DCM_TARGET static I gather(const int32_t* base, I index) { return _mm256_i32gather_epi32(base, index, 4); }
  DCM_TARGET static F gather(const float* base, I index) { return _mm256_i32gather_ps(base, index, 4); }
  DCM_TARGET static F gather_where(const float* base, I index, uint32_t m) {  // 0 elsewhere
    return _mm256_mask_i32gather_ps(_mm256_setzero_ps(), base, index, _mm256_castsi256_ps(lanes(m)), 4);
  }
  DCM_TARGET static uint32_t less_equal(F a, F b) { return bits(_mm256_cmp_ps(a, b, _CMP_LE_OQ)); }
  DCM_TARGET static uint32_t less(F a, F b) { return bits(_mm256_cmp_ps(a, b, _CMP_LT_OQ)); }
  DCM_TARGET static uint32_t equal(I a, I b) { return bits(_mm256_castsi256_ps(_mm256_cmpeq_epi32(a, b))); }
  DCM_TARGET static I add_where(I a, uint32_t m, I b) { return _mm256_add_epi32(a, _mm256_and_si256(lanes(m), b)); }
  DCM_TARGET static I set_where(I a, uint32_t m, int32_t x) { return _mm256_blendv_epi8(a, _mm256_set1_epi32(x), lanes(m)); }
  DCM_TARGET static F select(uint32_t m, F yes, F no) { return _mm256_blendv_ps(no, yes, _mm256_castsi256_ps(lanes(m))); }
  DCM_TARGET static F pick(uint32_t m, float yes, float no) { return select(m, set1f(yes), set1f(no)); }
  DCM_TARGET static I load(const int32_t* p) { return _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)); }
  DCM_TARGET static F load(const float* p) { return _mm256_loadu_ps(p); }
  DCM_TARGET static void store(int32_t* p, I x) { _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), x); }
  DCM_TARGET static void store(float* p, F x) { _mm256_storeu_ps(p, x); }
  DCM_TARGET static I load_i64(const int64_t* p) {  // 8 int64 -> 8 int32 (their low halves)
    const __m256i even = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
    const __m256i lo = _mm256_permutevar8x32_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)), even);
    const __m256i hi = _mm256_permutevar8x32_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p + 4)), even);
    return _mm256_blend_epi32(lo, hi, 0xF0);
  }
  DCM_TARGET static void store_i64(int64_t* p, I x) {
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), _mm256_cvtepi32_epi64(_mm256_castsi256_si128(x)));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(p + 4), _mm256_cvtepi32_epi64(_mm256_extracti128_si256(x, 1)));
  }
  DCM_TARGET static uint32_t load_bools(const void* p) {  // 8 bytes of 0 / 1
    const __m128i bytes = _mm_loadl_epi64(static_cast<const __m128i*>(p));
    return static_cast<uint32_t>(_mm_movemask_epi8(_mm_cmpgt_epi8(bytes, _mm_setzero_si128()))) & 0xFFu;
  }
  DCM_TARGET static void store_bools(void* p, uint32_t m) {
    uint8_t* bytes = static_cast<uint8_t*>(p);
    for (int l = 0; l < 8; ++l) bytes[l] = m >> l & 1u;
  }
};

#include "vector_walk.h"
#undef DCM_TARGET
}  // namespace avx2

static bool has_avx512() {
  static const bool has = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                          __builtin_cpu_supports("avx512cd") && __builtin_cpu_supports("avx512dq") &&
                          __builtin_cpu_supports("avx512vl");
  return has;
}

static bool has_avx2() {
  static const bool has = __builtin_cpu_supports("avx2");
  return has;
}
#else
static bool has_avx512() { return false; }
static bool has_avx2() { return false; }
#endif

// The widest vectors this step may take: as wide as Step.simd allows (0, 256 or 512 bits)
// and this CPU has, whoever set it; 0: robot by robot.
static int64_t vector_width(const Step& s) {
  if (s.simd >= 512 && has_avx512()) return 512;
  if (s.simd >= 256 && has_avx2()) return 256;
  return 0;
}

static bool vector_applies(const Step& s) {
  const bool team = s.n == 2 || s.n == 4 || s.n == 8;
  return vector_width(s) && team && s.E > 1 && !s.cum_per_sample && s.vmax != nullptr;
}

// The environment loop in vectors where they apply: the width walked (0: none, nothing done).
static int64_t step_vectors(const Step& s) {
  if (!vector_applies(s)) return 0;
#ifdef DCM_VECTORS
  if (vector_width(s) == 512) return avx512::env_loop(s) ? 512 : 0;
  return avx2::env_loop(s) ? 256 : 0;
#else
  return 0;
#endif
}

// The statistics pass over [begin, end) in the widest vectors allowed; where the scalar loop
// takes over.
static int64_t update_stats_vectors(const Step& s, int64_t begin, int64_t end) {
#ifdef DCM_VECTORS
  switch (vector_width(s)) {
    case 512: return avx512::update_stats(s, begin, end);
    case 256: return avx2::update_stats(s, begin, end);
  }
#endif
  return begin;
}

// The mean rule in vectors (AVX-512 only: it needs conflict detection and a scatter); where
// the scalar loop takes over.
static int64_t scatter_mean_vectors(const Step& s, int64_t first, int64_t last) {
#ifdef DCM_VECTORS
  if (vector_width(s) == 512) return avx512::scatter_mean(s, first, last);
#endif
  return 0;
}

static void scatter_mean(const Step& s, bool small) {
  const int64_t n = s.n;
#pragma omp parallel
  {
    if (small) {
#pragma omp for schedule(static)
      for (int64_t e = 0; e < table_entries(s); ++e) s.counts[e] = 1.0f / entry_count(s, e);
    }  // (the loop's barrier: every 1 / count is written before any is read)
    FOR_THIS_THREADS_ROBOTS(first, last);
    // the vectors' samples first (in sample order), then the rest robot by robot
    const int64_t start = small && 16 % n == 0 ? scatter_mean_vectors(s, first, last) / n : 0;
    for (int64_t b = start; b < s.B; ++b)
      for (int64_t i = first; i < last; ++i) add_to_entry(s, b * n + i, small);
  }
}

extern "C" {

// The largest n the per-environment buffers above hold.
int64_t dcm_native_max_robots() { return 64; }

// How many threads an OpenMP region starts here (the slots of the count scratch).
int64_t dcm_native_threads() { return omp_get_max_threads(); }

// The widest vectors this CPU runs, in bits: 512 (AVX-512 F, BW, CD, DQ and VL), 256 (AVX2)
// or 0.
int64_t dcm_native_vector_bits() { return has_avx512() ? 512 : has_avx2() ? 256 : 0; }

// The step; returns the width of the vectors its environment loop walked in (512 or 256
// bits), or 0 where it walked robot by robot.
int64_t dcm_native_moving_target_step(const Step* step) {
  const Step& s = *step;
  const int64_t vectors = step_vectors(s);
  if (!vectors) {
    switch (s.n) {  // the common team sizes, unrolled
      case 2: for_each_env<2>(s); break;
      case 4: for_each_env<4>(s); break;
      case 8: for_each_env<8>(s); break;
      default: for_each_env<0>(s);
    }
  }
  if (s.E == 1) return vectors;  // each run's one env updated its own entries in place
  const bool small = small_table(s);
  scatter_mean(s, small);
  const int64_t N = s.B * s.n, entries = table_entries(s);
#pragma omp parallel
  {
    // blocks of 256 samples, each in vectors (with a small table) and its tail one by one
    const int64_t blocks = (N + 255) / 256;
#pragma omp for schedule(static)
    for (int64_t block = 0; block < blocks; ++block) {
      const int64_t begin = block * 256, end = std::min(N, begin + 256);
      for (int64_t k = small ? update_stats_vectors(s, begin, end) : begin; k < end; ++k) {
        const float old = s.q_before ? s.q_before[s.index[k]] : s.q_old[k];
        add_update_stats(s, k, share_of(s, k, small), s.q[s.index[k]] - old);
      }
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
  return vectors;
}

}  // extern "C"
