//! What the root package's benchmarks share: their command-line flags.

/// The value after flag `name` on the command line (`cargo bench --bench X -- NAME VALUE`),
/// or `default`.
pub fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_owned())
}
