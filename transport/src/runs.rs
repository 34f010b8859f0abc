//! Many runs over one session: one thread per run, joined in order.

/// Serves each of `runs` on its own thread with `serve` and returns each run's result, in
/// order; a run whose thread panicked gives `panicked()`.
pub fn one_thread_per_run<I, T, E>(
    runs: impl IntoIterator<Item = I>,
    serve: impl Fn(I) -> Result<T, E> + Sync,
    panicked: impl Fn() -> E,
) -> Vec<Result<T, E>>
where
    I: Send,
    T: Send,
    E: Send,
{
    let serve = &serve;
    std::thread::scope(|scope| {
        let handles: Vec<_> = runs
            .into_iter()
            .map(|run| scope.spawn(move || serve(run)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(panicked())))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::one_thread_per_run;

    #[test]
    fn results_come_back_in_order() {
        let out = one_thread_per_run(
            0..4u32,
            |i| if i == 2 { Err(i) } else { Ok(i * 10) },
            || u32::MAX,
        );
        assert_eq!(out, vec![Ok(0), Ok(10), Err(2), Ok(30)]);
    }
}
