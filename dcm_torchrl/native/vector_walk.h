// The vector walk of moving_target_step.cpp, written once for any vector width.
//
// Included by moving_target_step.cpp once per instruction set, inside a namespace of its own
// that first defines `W`, the width's operations (Avx512, Avx2 there), and `DCM_TARGET`, the
// target attribute every function here is compiled with. So one text gives an AVX-512 and an
// AVX2 walk, each taken only on a CPU that has it.
//
// A sample per lane: W::L lanes, N robots an environment, W::L / N environments a vector.
// Every lane computes what the robot-by-robot walk computes for its sample, with the same
// float32 operations in the same order (a sum over an environment's robots is still taken
// left to right, one lane at a time), so the walks agree bit for bit (tests/test_native.py
// trains each against the eager step). Masks are bit sets (bit l: lane l); W turns them into
// its own form.

// Each lane: its environment's robots' x added left to right, ((x_0 + x_1) + x_2) + ...
// (row_sum's order), one broadcast of a lane at a time.
template <int N>
DCM_TARGET inline typename W::F team_sum(typename W::F x, typename W::I team_first) {
  typename W::F total = W::permute(x, team_first);
  for (int j = 1; j < N; ++j) total = W::add(total, W::permute(x, W::add(team_first, W::set1(j))));
  return total;
}

DCM_TARGET inline typename W::F mix_values(const Step& s, typename W::F x, typename W::F sum) {  // mix_value
  switch (s.mix_kind) {
    case 1: return x;
    case 2: return W::mul(W::set1f(s.mix_a), x);
    case 3: return W::mul(W::set1f(s.mix_b), sum);
    default: return W::add(W::mul(W::set1f(s.mix_a), x), W::mul(W::set1f(s.mix_b), sum));
  }
}

DCM_TARGET inline typename W::I hash(typename W::I x) {  // mix32, lane by lane
  x = W::bit_xor(x, W::template shift_right<16>(x));
  x = W::mul(x, W::set1(0x7FEB352D));
  x = W::bit_xor(x, W::template shift_right<15>(x));
  x = W::mul(x, W::set1(static_cast<int32_t>(0x846CA68Bu)));
  return W::bit_xor(x, W::template shift_right<16>(x));
}

// A mask of the lanes of the environments whose bit is set in `envs` (bit e: environment e).
template <int N>
inline uint32_t lanes_of(uint32_t envs) {
  uint32_t lanes = 0;
  for (int e = 0; e < W::L / N; ++e)
    if (envs >> e & 1u) lanes |= ((1u << N) - 1u) << (e * N);
  return lanes;
}

// The W::L / N environments from b: their samples k0 = b N ... k0 + W::L - 1.
template <int N>
DCM_TARGET static void step_vector(const Step& s, int64_t b, float* counts) {
  using I = typename W::I;
  using F = typename W::F;
  constexpr int V = W::L / N;  // environments in the vector
  constexpr uint32_t TEAM = (1u << N) - 1u, ALL = (1u << W::L) - 1u;  // a team's lanes, all lanes
  const int64_t k0 = b * N, A = s.A, K = s.K, C = s.C, S = s.S;
  const I lane = W::iota();
  const I robot = W::bit_and(lane, W::set1(N - 1));  // i of each lane
  const I team_first = W::sub(lane, robot);         // lane of robot 0

  // the environments' numbers, broadcast into each environment's lanes (not stored as
  // scalars and loaded as a vector, which stalls: the load cannot be forwarded the stores)
  int64_t target[V];
  I run_row = W::set1(0), policy_key = run_row, targets = run_row;
  int64_t run = b / s.E, into = b - run * s.E;  // env b + e: run `run`, `into` envs into it
  for (int e = 0; e < V; ++e, ++into) {
    if (into == s.E) ++run, into = 0;
    const uint32_t lanes = lanes_of<N>(1u << e);
    target[e] = s.target_cell[b + e];
    run_row = W::set_where(run_row, lanes, static_cast<int32_t>(run * N * S));
    policy_key = W::set_where(policy_key, lanes, static_cast<int32_t>(static_cast<uint32_t>(s.policy_keys[b + e])));
    targets = W::set_where(targets, lanes, static_cast<int32_t>(target[e]));
  }
  const I row0 = W::add(run_row, W::mul(robot, W::set1(static_cast<int32_t>(S))));
  const I row = W::add(row0, W::load_i64(s.obs + k0));  // the table row of each sample's observation
  const uint32_t was_holding = W::load_bools(s.waiting + k0);

  // 1. act: the inverse CDF of the row's partial sums at one uniform per robot.
  const I salted = W::bit_xor(policy_key, W::set1(static_cast<int32_t>(s.policy_salt)));
  const I draw = hash(W::add(salted, W::mul(robot, W::set1(static_cast<int32_t>(GOLDEN)))));
  const F top = W::to_float(W::template shift_right<8>(draw));  // < 2^24: exact
  const F u = W::mul(W::add(top, W::set1f(0.5f)), W::set1f(1.0f / 16777216.0f));
  const I cum_at = W::mul(row, W::set1(static_cast<int32_t>(A)));
  const F x = W::mul(u, W::gather(s.cum, W::add(cum_at, W::set1(static_cast<int32_t>(A - 1)))));
  I action = W::set1(0);
  for (int64_t k = 0; k < A - 1; ++k) {
    const F c = W::gather(s.cum, W::add(cum_at, W::set1(static_cast<int32_t>(k))));
    action = W::add_where(action, W::less_equal(c, x), W::set1(1));
  }
  // 2. searching robots move (the lookup's frozen half keeps holders in place, reward 0).
  I key = W::add(W::mul(W::load_i64(s.cell + k0), W::set1(static_cast<int32_t>(K))), action);
  key = W::add_where(key, was_holding, W::set1(static_cast<int32_t>(C * K)));
  const I pos = W::gather(s.next_cell, key);
  F reward = W::gather(s.move_reward, key);
  uint32_t grabbed = W::equal(pos, targets) & ~was_holding & ALL;
  uint32_t hold = was_holding | grabbed;
  // 3. per environment: an unheld target moves; robots on its new cell grab it.
  if (s.target_moves) {
    for (int e = 0; e < V; ++e) {
      const int64_t t = moved_target(s, b + e, target[e], (hold >> (e * N)) & TEAM);
      target[e] = t;
      s.target_cell[b + e] = t;
      targets = W::set_where(targets, lanes_of<N>(1u << e), static_cast<int32_t>(t));
    }
    const uint32_t caught = W::equal(pos, targets) & ~hold & ALL;
    grabbed |= caught;
    hold |= caught;
  }
  uint32_t terminated = 0, done = 0;
  for (int e = 0; e < V; ++e) {
    const bool all_holding = ((hold >> (e * N)) & TEAM) == TEAM;
    const int64_t steps = s.step_count[b + e] + 1;
    s.step_count[b + e] = steps;
    terminated |= static_cast<uint32_t>(all_holding) << e;
    done |= static_cast<uint32_t>(all_holding || steps >= s.max_steps) << e;
  }
  reward = W::add(reward, W::mul(W::set1f(s.grab_reward), W::pick(grabbed, 1.0f, 0.0f)));

  // 4. the TD error of every robot: y_i = R_i + gamma (1 - term) sum_j f(i, j) V_j(s'_j).
  const I holding_base = W::add_where(W::set1(0), hold, W::set1(static_cast<int32_t>(C)));
  const I obs_at = W::add(W::mul(W::add(holding_base, targets), W::set1(static_cast<int32_t>(C))), pos);
  const I next_ob = W::gather(s.observation_table, obs_at);
  const F value = W::gather(s.vmax, W::add(row0, next_ob));
  F fv;
  if (s.waiting_mode == 1) {  // excluded: row i of f renormalised over the robots that acted
    const F acted = W::pick(was_holding, 0.0f, 1.0f);
    const F weighted = W::mul(acted, value);
    F denominator = mix_values(s, acted, team_sum<N>(acted, team_first));
    const F tiny = W::set1f(1.17549435e-38f);  // clamp_min(tiny)
    denominator = W::select(W::less(denominator, tiny), tiny, denominator);
    fv = W::div(mix_values(s, weighted, team_sum<N>(weighted, team_first)), denominator);
  } else {
    fv = mix_values(s, value, team_sum<N>(value, team_first));
  }
  const F discount = W::mul(W::set1f(s.gamma), W::pick(lanes_of<N>(terminated), 0.0f, 1.0f));
  F r = reward;
  uint32_t update = ~was_holding & ALL;
  if (s.waiting_mode == 2) {  // learn: waiting robots too, with the waiting reward
    r = W::select(was_holding, W::set1f(s.waiting_reward), r);
    update = ALL;
  }
  const I entry = W::add(W::mul(row, W::set1(static_cast<int32_t>(A))), action);
  const F q_taken = W::gather(s.q, entry);
  F d = W::sub(W::add(r, W::mul(discount, fv)), q_taken);
  if (s.has_scale) d = W::mul(d, W::set1f(s.scale));
  alignas(64) int32_t entries[W::L];  // read back lane by lane from here, not from s.index
  W::store(entries, entry);
  for (uint32_t m = update; m; m &= m - 1) counts[entries[__builtin_ctz(m)]] += 1.0f;  // += 0: no change
  W::store(s.index + k0, entry);
  if (s.q_before == nullptr) W::store(s.q_old + k0, q_taken);
  W::store(s.delta + k0, d);
  W::store_bools(s.weight + k0, update);

  // 5. episode metrics (TrainingMetrics.record's first half).
  const F ret = W::add(W::load(s.ret + k0), reward);
  alignas(64) float mean[W::L];
  W::store(mean, W::div(team_sum<N>(ret, team_first), W::set1f(static_cast<float>(N))));
  W::store(s.ret + k0, W::mul(ret, W::pick(lanes_of<N>(done), 0.0f, 1.0f)));
  for (int e = 0; e < V; ++e) record_episode(s, b + e, mean[e * N], terminated >> e & 1u, done >> e & 1u);
  W::store_i64(s.cell + k0, pos);
  W::store_i64(s.obs + k0, next_ob);
  W::store_bools(s.waiting + k0, hold);

  // 6. restart a finished environment (over the stores above).
  for (uint32_t m = done; m; m &= m - 1) {
    const int64_t env = b + __builtin_ctz(m);
    restart(s, env, N, s.cell + env * N, s.waiting + env * N, s.obs + env * N);
  }
}

// The environment loop in vectors (and its last B mod W::L / N environments robot by robot);
// false, having done nothing, when B is under one vector.
template <int N>
DCM_TARGET static bool for_each_vector(const Step& s) {
  constexpr int V = W::L / N;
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

DCM_TARGET static bool env_loop(const Step& s) {
  switch (s.n) {
    case 2: return for_each_vector<2>(s);
    case 4: return for_each_vector<4>(s);
    default: return for_each_vector<8>(s);
  }
}

// The statistics pass (a small table: share = weight ? 1 / count : 0 from slot 0) over the
// samples [begin, end) in vectors; returns where the scalar loop takes over.
DCM_TARGET static int64_t update_stats(const Step& s, int64_t begin, int64_t end) {
  using F = typename W::F;
  int64_t k = begin;
  for (; k + W::L <= end; k += W::L) {
    const typename W::I entry = W::load(s.index + k);
    const F share = W::gather_where(s.counts, entry, W::load_bools(s.weight + k));  // else 0
    const F old = s.q_before ? W::gather(s.q_before, entry) : W::load(s.q_old + k);
    const F weighted = W::mul(share, W::sub(W::gather(s.q, entry), old));
    float* dq = s.dq + k;
    W::store(dq, W::add(W::load(dq), weighted));
    dq += s.dq_stride;
    W::store(dq, W::add(W::load(dq), W::abs(weighted)));
    dq += s.dq_stride;
    W::store(dq, W::add(W::load(dq), share));
  }
  return k;
}
