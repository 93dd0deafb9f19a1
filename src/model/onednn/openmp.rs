//! How oneDNN's OpenMP threads wait between parallel regions. libgomp's default lets an idle
//! thread spin for about 300,000 iterations before it sleeps: between the back-to-back matmuls of
//! one forward that saves a wake-up, but when a simulator or renderer shares the cores (a
//! visual-MPC loop on the same 2-core host), the spinning threads take the cycles the other
//! processes need. A short spin keeps the first and gives up the second: measured on the 2-core
//! AMX machine (README, Measured), `GOMP_SPINCOUNT=10000` scores a lone 300 × 4 request as fast
//! as the default (4.38 / 4.57 s against 4.49 / 4.38 s; `OMP_WAIT_POLICY=passive` 5.63 / 6.35 s)
//! and a G = 300 visual-MPC step beside the simulator's workers in 14.1 / 14.8 s (default spin
//! 16.6 / 18.9 s, passive 14.2 / 15.1 s).
//!
//! libgomp reads its settings when it is loaded (with oneDNN, at the first model load), so the
//! binaries call [`default_spin`] first thing in `main`, before any thread starts.

/// The spin count set where the user set neither `OMP_WAIT_POLICY` nor `GOMP_SPINCOUNT`.
pub const DEFAULT_SPINCOUNT: &str = "10000";

/// The variable to set, given what is set now (`get` looks a variable up): `GOMP_SPINCOUNT` =
/// [`DEFAULT_SPINCOUNT`] unless the user chose a wait policy or a spin count (theirs wins).
pub fn spin_setting(get: impl Fn(&str) -> Option<String>) -> Option<(&'static str, &'static str)> {
    let chosen = ["OMP_WAIT_POLICY", "GOMP_SPINCOUNT"]
        .iter()
        .any(|k| get(k).is_some());
    (!chosen).then_some(("GOMP_SPINCOUNT", DEFAULT_SPINCOUNT))
}

/// Applies [`spin_setting`] to this process's environment. Call it before any thread starts
/// (first thing in `main`, before an async runtime is built): setting the environment while
/// other threads may read it is a race. Returns what it set.
pub fn default_spin() -> Option<(&'static str, &'static str)> {
    let set = spin_setting(|k| std::env::var_os(k).map(|v| v.to_string_lossy().into_owned()));
    if let Some((k, v)) = set {
        std::env::set_var(k, v);
    }
    set
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_short_spin_unless_the_user_chose_how_threads_wait() {
        assert_eq!(
            spin_setting(|_| None),
            Some(("GOMP_SPINCOUNT", DEFAULT_SPINCOUNT))
        );
        let only = |name: &'static str| move |k: &str| (k == name).then(|| "x".to_string());
        assert_eq!(spin_setting(only("OMP_WAIT_POLICY")), None);
        assert_eq!(spin_setting(only("GOMP_SPINCOUNT")), None);
        assert_eq!(
            spin_setting(only("OMP_NUM_THREADS")),
            Some(("GOMP_SPINCOUNT", DEFAULT_SPINCOUNT))
        );
    }
}
