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
// Each part has two walks: robot by robot (any CPU, any configuration the Python side
// accepts), and sixteen samples at a time with AVX-512 where the CPU has it and the
// configuration is the common one (a shared table; see step_vector). A step is bound by
// instructions, not by memory, so the vector walk is about twice as fast; both give the same
// bits, and the tests train both against the eager step.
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
  int64_t simd;  // 1: vectors where the CPU has AVX-512 and they apply, 0: robot by robot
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

// ---------------------------------------------------------------------------------------------
// The same step, sixteen samples at a time (AVX-512): N robots an environment, 16 / N
// environments a vector. Every lane computes what the robot-by-robot walk computes for its
// sample, with the same float32 operations in the same order (a sum over an environment's
// robots is still taken left to right, one lane at a time), so the two agree bit for bit
// (tests/test_native.py runs both). It covers the shared table (E > 1) with per-row partial
// sums and max_a Q, and N in {2, 4, 8}; vector_applies says when, and everything else
// walks robot by robot. Compiled for AVX-512 whatever the build's flags (target attribute) and
// taken only on a CPU that has it (vectors_allowed, whatever Step.simd asks).
#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define DCM_AVX512 __attribute__((target("avx512f,avx512bw,avx512cd,avx512dq,avx512vl")))

static bool has_avx512() {
  static const bool has = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                          __builtin_cpu_supports("avx512cd") && __builtin_cpu_supports("avx512dq") &&
                          __builtin_cpu_supports("avx512vl");
  return has;
}

// Whether the vectors may run: asked for (s.simd) and on a CPU that has them, whoever asks.
static bool vectors_allowed(const Step& s) { return s.simd && has_avx512(); }

static bool vector_applies(const Step& s) {
  const bool team = s.n == 2 || s.n == 4 || s.n == 8;
  return vectors_allowed(s) && team && s.E > 1 && !s.cum_per_sample && s.vmax != nullptr;
}

namespace {

DCM_AVX512 inline __m512i mix32x(__m512i x) {  // mix32, lane by lane
  x = _mm512_xor_si512(x, _mm512_srli_epi32(x, 16));
  x = _mm512_mullo_epi32(x, _mm512_set1_epi32(0x7FEB352D));
  x = _mm512_xor_si512(x, _mm512_srli_epi32(x, 15));
  x = _mm512_mullo_epi32(x, _mm512_set1_epi32(static_cast<int32_t>(0x846CA68Bu)));
  return _mm512_xor_si512(x, _mm512_srli_epi32(x, 16));
}

DCM_AVX512 inline __m512i load_i64_as_i32(const int64_t* p) {  // 16 int64 -> 16 int32
  const __m256i lo = _mm512_cvtepi64_epi32(_mm512_loadu_si512(p));
  const __m256i hi = _mm512_cvtepi64_epi32(_mm512_loadu_si512(p + 8));
  return _mm512_inserti64x4(_mm512_castsi256_si512(lo), hi, 1);
}

DCM_AVX512 inline void store_i32_as_i64(int64_t* p, __m512i x) {
  _mm512_storeu_si512(p, _mm512_cvtepi32_epi64(_mm512_castsi512_si256(x)));
  _mm512_storeu_si512(p + 8, _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64(x, 1)));
}

DCM_AVX512 inline __m512 pick(__mmask16 m, float yes, float no) {
  return _mm512_mask_blend_ps(m, _mm512_set1_ps(no), _mm512_set1_ps(yes));
}

// Each lane: its environment's robots' x added left to right, ((x_0 + x_1) + x_2) + ...
// (row_sum's order), one broadcast of a lane at a time.
template <int N>
DCM_AVX512 inline __m512 team_sum(__m512 x, __m512i team_first) {
  __m512 total = _mm512_permutexvar_ps(team_first, x);
  for (int j = 1; j < N; ++j)
    total = _mm512_add_ps(total, _mm512_permutexvar_ps(_mm512_add_epi32(team_first, _mm512_set1_epi32(j)), x));
  return total;
}

DCM_AVX512 inline __m512 mix_values(const Step& s, __m512 x, __m512 sum) {  // mix_value
  switch (s.mix_kind) {
    case 1: return x;
    case 2: return _mm512_mul_ps(_mm512_set1_ps(s.mix_a), x);
    case 3: return _mm512_mul_ps(_mm512_set1_ps(s.mix_b), sum);
    default:
      return _mm512_add_ps(_mm512_mul_ps(_mm512_set1_ps(s.mix_a), x), _mm512_mul_ps(_mm512_set1_ps(s.mix_b), sum));
  }
}

// A mask of the lanes of the environments whose bit is set in `envs` (bit e: environment e).
template <int N>
inline __mmask16 lanes_of(uint32_t envs) {
  uint32_t lanes = 0;
  for (int e = 0; e < 16 / N; ++e)
    if (envs >> e & 1u) lanes |= ((1u << N) - 1u) << (e * N);
  return static_cast<__mmask16>(lanes);
}

}  // namespace

// The 16 / N environments from b: their 16 samples k0 = b N ... k0 + 15.
template <int N>
DCM_AVX512 static void step_vector(const Step& s, int64_t b, float* counts) {
  constexpr int V = 16 / N;  // environments in the vector
  const int64_t k0 = b * N, A = s.A, K = s.K, C = s.C, S = s.S;
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512i robot = _mm512_and_si512(lane, _mm512_set1_epi32(N - 1));  // i of each lane
  const __m512i team_first = _mm512_sub_epi32(lane, robot);               // lane of robot 0

  // the environments' numbers, then one per lane (broadcast into each environment's lanes:
  // no trip through memory, which a vector load of scalar stores would stall on)
  int64_t target[V];
  __m512i run_row = _mm512_setzero_si512(), policy_key = _mm512_setzero_si512(), targets = run_row;
  int64_t run = b / s.E, into = b - run * s.E;  // env b + e: run `run`, `into` envs into it
  for (int e = 0; e < V; ++e, ++into) {
    if (into == s.E) ++run, into = 0;
    const __mmask16 lanes = lanes_of<N>(1u << e);
    target[e] = s.target_cell[b + e];
    run_row = _mm512_mask_set1_epi32(run_row, lanes, static_cast<int32_t>(run * N * S));
    policy_key = _mm512_mask_set1_epi32(policy_key, lanes, static_cast<int32_t>(static_cast<uint32_t>(s.policy_keys[b + e])));
    targets = _mm512_mask_set1_epi32(targets, lanes, static_cast<int32_t>(target[e]));
  }
  const __m512i row0 = _mm512_add_epi32(run_row, _mm512_mullo_epi32(robot, _mm512_set1_epi32(static_cast<int32_t>(S))));
  const __m512i ob = load_i64_as_i32(s.obs + k0);
  const __m512i row = _mm512_add_epi32(row0, ob);  // the table row of each sample's observation
  const __m128i hold_bytes = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s.waiting + k0));
  const __mmask16 was_holding = _mm_test_epi8_mask(hold_bytes, hold_bytes);

  // 1. act: the inverse CDF of the row's partial sums at one uniform per robot.
  const __m512i salted = _mm512_xor_si512(policy_key, _mm512_set1_epi32(static_cast<int32_t>(s.policy_salt)));
  const __m512i draw = mix32x(_mm512_add_epi32(salted, _mm512_mullo_epi32(robot, _mm512_set1_epi32(static_cast<int32_t>(GOLDEN)))));
  const __m512 top = _mm512_cvtepi32_ps(_mm512_srli_epi32(draw, 8));  // < 2^24: exact
  const __m512 u = _mm512_mul_ps(_mm512_add_ps(top, _mm512_set1_ps(0.5f)), _mm512_set1_ps(1.0f / 16777216.0f));
  const __m512i cum_at = _mm512_mullo_epi32(row, _mm512_set1_epi32(static_cast<int32_t>(A)));
  const __m512 last = _mm512_i32gather_ps(_mm512_add_epi32(cum_at, _mm512_set1_epi32(static_cast<int32_t>(A - 1))), s.cum, 4);
  const __m512 x = _mm512_mul_ps(u, last);
  __m512i action = _mm512_setzero_si512();
  for (int64_t k = 0; k < A - 1; ++k) {
    const __m512 c = _mm512_i32gather_ps(_mm512_add_epi32(cum_at, _mm512_set1_epi32(static_cast<int32_t>(k))), s.cum, 4);
    action = _mm512_mask_add_epi32(action, _mm512_cmp_ps_mask(c, x, _CMP_LE_OQ), action, _mm512_set1_epi32(1));
  }
  // 2. searching robots move (the lookup's frozen half keeps holders in place, reward 0).
  __m512i key = _mm512_add_epi32(_mm512_mullo_epi32(load_i64_as_i32(s.cell + k0), _mm512_set1_epi32(static_cast<int32_t>(K))), action);
  key = _mm512_mask_add_epi32(key, was_holding, key, _mm512_set1_epi32(static_cast<int32_t>(C * K)));
  const __m512i pos = _mm512_i32gather_epi32(key, s.next_cell, 4);
  __m512 reward = _mm512_i32gather_ps(key, s.move_reward, 4);
  __mmask16 grabbed = _mm512_mask_cmpeq_epi32_mask(static_cast<__mmask16>(~was_holding), pos, targets);
  __mmask16 hold = was_holding | grabbed;
  // 3. per environment: an unheld target moves; robots on its new cell grab it.
  if (s.target_moves) {
    for (int e = 0; e < V; ++e) {
      const bool any_holding = (hold >> (e * N)) & ((1u << N) - 1u);
      const int64_t t = moved_target(s, b + e, target[e], any_holding);
      target[e] = t;
      s.target_cell[b + e] = t;
      targets = _mm512_mask_set1_epi32(targets, lanes_of<N>(1u << e), static_cast<int32_t>(t));
    }
    const __mmask16 caught = _mm512_mask_cmpeq_epi32_mask(static_cast<__mmask16>(~hold), pos, targets);
    grabbed |= caught;
    hold |= caught;
  }
  uint32_t terminated = 0, done = 0;
  for (int e = 0; e < V; ++e) {
    const bool all_holding = ((hold >> (e * N)) & ((1u << N) - 1u)) == ((1u << N) - 1u);
    const int64_t steps = s.step_count[b + e] + 1;
    s.step_count[b + e] = steps;
    terminated |= static_cast<uint32_t>(all_holding) << e;
    done |= static_cast<uint32_t>(all_holding || steps >= s.max_steps) << e;
  }
  const __mmask16 terminated_lanes = lanes_of<N>(terminated);
  reward = _mm512_add_ps(reward, _mm512_mul_ps(_mm512_set1_ps(s.grab_reward), pick(grabbed, 1.0f, 0.0f)));

  // 4. the TD error of every robot: y_i = R_i + gamma (1 - term) sum_j f(i, j) V_j(s'_j).
  const __m512i holding_base = _mm512_maskz_mov_epi32(hold, _mm512_set1_epi32(static_cast<int32_t>(C)));
  const __m512i obs_at = _mm512_add_epi32(
      _mm512_mullo_epi32(_mm512_add_epi32(holding_base, targets), _mm512_set1_epi32(static_cast<int32_t>(C))), pos);
  const __m512i next_ob = _mm512_i32gather_epi32(obs_at, s.observation_table, 4);
  const __m512 value = _mm512_i32gather_ps(_mm512_add_epi32(row0, next_ob), s.vmax, 4);
  __m512 fv;
  if (s.waiting_mode == 1) {  // excluded: row i of f renormalised over the robots that acted
    const __m512 acted = pick(was_holding, 0.0f, 1.0f);
    const __m512 weighted = _mm512_mul_ps(acted, value);
    __m512 denominator = mix_values(s, acted, team_sum<N>(acted, team_first));
    const __m512 tiny = _mm512_set1_ps(1.17549435e-38f);  // clamp_min(tiny)
    denominator = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(denominator, tiny, _CMP_LT_OQ), denominator, tiny);
    fv = _mm512_div_ps(mix_values(s, weighted, team_sum<N>(weighted, team_first)), denominator);
  } else {
    fv = mix_values(s, value, team_sum<N>(value, team_first));
  }
  const __m512 discount = _mm512_mul_ps(_mm512_set1_ps(s.gamma), pick(terminated_lanes, 0.0f, 1.0f));
  __m512 r = reward;
  __mmask16 update = static_cast<__mmask16>(~was_holding);
  if (s.waiting_mode == 2) {  // learn: waiting robots too, with the waiting reward
    r = _mm512_mask_blend_ps(was_holding, r, _mm512_set1_ps(s.waiting_reward));
    update = 0xFFFF;
  }
  const __m512i entry = _mm512_add_epi32(_mm512_mullo_epi32(row, _mm512_set1_epi32(static_cast<int32_t>(A))), action);
  const __m512 q_taken = _mm512_i32gather_ps(entry, s.q, 4);
  __m512 d = _mm512_sub_ps(_mm512_add_ps(r, _mm512_mul_ps(discount, fv)), q_taken);
  if (s.has_scale) d = _mm512_mul_ps(d, _mm512_set1_ps(s.scale));
  alignas(64) int32_t entries[16];
  _mm512_store_si512(entries, entry);
  for (uint32_t m = update; m; m &= m - 1) counts[entries[__builtin_ctz(m)]] += 1.0f;  // += 0: no change
  _mm512_storeu_si512(s.index + k0, entry);
  if (s.q_before == nullptr) _mm512_storeu_ps(s.q_old + k0, q_taken);
  _mm512_storeu_ps(s.delta + k0, d);
  _mm_storeu_si128(reinterpret_cast<__m128i*>(s.weight + k0), _mm_maskz_mov_epi8(update, _mm_set1_epi8(1)));

  // 5. episode metrics (TrainingMetrics.record's first half).
  __m512 ret = _mm512_add_ps(_mm512_loadu_ps(s.ret + k0), reward);
  const __m512 mean_return = _mm512_div_ps(team_sum<N>(ret, team_first), _mm512_set1_ps(static_cast<float>(N)));
  alignas(64) float mean[16];
  _mm512_store_ps(mean, mean_return);
  const __mmask16 done_lanes = lanes_of<N>(done);
  _mm512_storeu_ps(s.ret + k0, _mm512_mul_ps(ret, pick(done_lanes, 0.0f, 1.0f)));
  for (int e = 0; e < V; ++e) record_episode(s, b + e, mean[e * N], terminated >> e & 1u, done >> e & 1u);
  store_i32_as_i64(s.cell + k0, pos);
  store_i32_as_i64(s.obs + k0, next_ob);
  _mm_storeu_si128(reinterpret_cast<__m128i*>(s.waiting + k0), _mm_maskz_mov_epi8(hold, _mm_set1_epi8(1)));

  // 6. restart a finished environment (over the stores above).
  for (uint32_t m = done; m; m &= m - 1) {
    const int64_t env = b + __builtin_ctz(m);
    restart(s, env, N, s.cell + env * N, s.waiting + env * N, s.obs + env * N);
  }
}

// The environment loop in vectors (and its last B mod 16 / N environments robot by robot);
// false, having done nothing, when B is under one vector.
template <int N>
static bool for_each_vector(const Step& s) {
  constexpr int V = 16 / N;
  if (s.B < V) return false;
  const int64_t vectors = s.B / V;
#pragma omp parallel num_threads(loop_threads(s))
  {
    float* counts = s.counts + omp_get_thread_num() * table_entries(s);
#pragma omp for schedule(static) nowait
    for (int64_t v = 0; v < vectors; ++v) step_vector<N>(s, v * V, counts);
#pragma omp for schedule(static)
    for (int64_t b = vectors * V; b < s.B; ++b) step_env<N>(s, b, counts);
  }
  return true;
}

// The environment loop in vectors where they apply; false: nothing done, it is the robot
// walk's.
static bool step_vectors(const Step& s) {
  if (!vector_applies(s)) return false;
  switch (s.n) {
    case 2: return for_each_vector<2>(s);
    case 4: return for_each_vector<4>(s);
    default: return for_each_vector<8>(s);
  }
}

#else
static bool step_vectors(const Step&) { return false; }
static bool has_avx512() { return false; }
static bool vectors_allowed(const Step&) { return false; }
#endif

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

// The vector forms of the mean rule and of the statistics (AVX-512, sixteen samples at a
// time, with a small table: share = weight ? 1 / count : 0 from slot 0). Same operations in
// the same order as the scalar loops they replace; a vector whose lanes of this thread name an
// entry twice takes the scalar loop, lane by lane, so each entry's sum keeps sample order.
#if defined(__x86_64__) && defined(__GNUC__)
DCM_AVX512 static int64_t scatter_mean_vectors(const Step& s, int64_t first, int64_t last) {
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
    const __m128i w = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s.weight + k));
    const __m512 share = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), _mm_test_epi8_mask(w, w) & own, entry, s.counts, 4);
    const __m512 q = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), own, entry, s.q, 4);
    const __m512 step = _mm512_mul_ps(_mm512_mul_ps(alpha, _mm512_loadu_ps(s.delta + k)), share);
    _mm512_mask_i32scatter_ps(s.q, own, entry, _mm512_add_ps(q, step), 4);
  }
  return k;  // the samples from k on are the scalar loop's
}

DCM_AVX512 static int64_t update_stats_vectors(const Step& s, int64_t begin, int64_t end) {
  int64_t k = begin;
  for (; k + 16 <= end; k += 16) {
    const __m512i entry = _mm512_loadu_si512(s.index + k);
    const __m128i w = _mm_loadu_si128(reinterpret_cast<const __m128i*>(s.weight + k));
    const __m512 share = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), _mm_test_epi8_mask(w, w), entry, s.counts, 4);
    const __m512 old = s.q_before ? _mm512_i32gather_ps(entry, s.q_before, 4) : _mm512_loadu_ps(s.q_old + k);
    const __m512 weighted = _mm512_mul_ps(share, _mm512_sub_ps(_mm512_i32gather_ps(entry, s.q, 4), old));
    float* dq = s.dq + k;
    _mm512_storeu_ps(dq, _mm512_add_ps(_mm512_loadu_ps(dq), weighted));
    dq += s.dq_stride;
    _mm512_storeu_ps(dq, _mm512_add_ps(_mm512_loadu_ps(dq), _mm512_abs_ps(weighted)));
    dq += s.dq_stride;
    _mm512_storeu_ps(dq, _mm512_add_ps(_mm512_loadu_ps(dq), share));
  }
  return k;
}
#else
static int64_t scatter_mean_vectors(const Step&, int64_t, int64_t) { return 0; }
static int64_t update_stats_vectors(const Step&, int64_t begin, int64_t) { return begin; }
#endif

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
    const int64_t start = vectors_allowed(s) && small && 16 % n == 0 ? scatter_mean_vectors(s, first, last) / n : 0;
    for (int64_t b = start; b < s.B; ++b)
      for (int64_t i = first; i < last; ++i) add_to_entry(s, b * n + i, small);
  }
}

extern "C" {

// The largest n the per-environment buffers above hold.
int64_t dcm_native_max_robots() { return 64; }

// How many threads an OpenMP region starts here (the slots of the count scratch).
int64_t dcm_native_threads() { return omp_get_max_threads(); }

// Whether this CPU runs the vector walk (AVX-512 F, BW, CD, DQ and VL).
int64_t dcm_native_has_avx512() { return has_avx512(); }

// The step; returns 1 where it walked the samples sixteen at a time, 0 robot by robot.
int64_t dcm_native_moving_target_step(const Step* step) {
  const Step& s = *step;
  const bool vectors = step_vectors(s);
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
      for (int64_t k = vectors_allowed(s) && small ? update_stats_vectors(s, begin, end) : begin; k < end; ++k) {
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
