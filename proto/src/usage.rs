//! What a process has used, for the line each binary logs as it exits (deploy/README.md's sizing
//! table is read from those lines): its CPU time, all threads, and its peak resident memory.
//! Read from Linux's `/proc/self`; elsewhere nothing is known.

/// The process's CPU time and peak RSS so far.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Usage {
    /// User plus system CPU seconds of every thread.
    pub cpu_secs: f64,
    /// Peak resident set size (`VmHWM`), MiB.
    pub peak_rss_mib: f64,
}

/// `/proc/<pid>/stat` counts in `USER_HZ` ticks, which Linux fixes at 100 for user space on
/// every architecture it runs on.
const USER_HZ: f64 = 100.0;

impl Usage {
    /// This process's usage, or `None` where `/proc/self` cannot be read.
    pub fn of_self() -> Option<Usage> {
        let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
        let status = std::fs::read_to_string("/proc/self/status").ok()?;
        Some(Usage { cpu_secs: cpu_secs(&stat)?, peak_rss_mib: peak_rss_mib(&status)? })
    }
}

impl Usage {
    /// CPU seconds to 10 ms, as the exit lines carry them.
    pub fn cpu_secs_rounded(&self) -> f64 {
        (self.cpu_secs * 100.0).round() / 100.0
    }

    /// Peak RSS to 0.1 MiB.
    pub fn peak_rss_mib_rounded(&self) -> f64 {
        (self.peak_rss_mib * 10.0).round() / 10.0
    }
}

/// utime + stime of a `/proc/<pid>/stat` line, seconds. The command name (field 2) is in
/// parentheses and may hold spaces, so fields are counted from the last `)`.
fn cpu_secs(stat: &str) -> Option<f64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut fields = rest.split_whitespace();
    // After the name: state is field 3, utime field 14, stime field 15.
    let utime: u64 = fields.nth(11)?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / USER_HZ)
}

fn peak_rss_mib(status: &str) -> Option<f64> {
    let kib: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().strip_suffix("kB")?.trim().parse().ok()?;
    Some(kib / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fields_are_counted_after_a_name_with_spaces() {
        let stat = "4242 (slot 0) R 1 2 3 4 5 6 7 8 9 10 250 75 0 0 20 0 9 0 100 200 300";
        assert_eq!(cpu_secs(stat), Some(3.25));
        assert_eq!(peak_rss_mib("Name:\tx\nVmHWM:\t  204800 kB\nVmRSS:\t1 kB\n"), Some(200.0));
        assert_eq!(peak_rss_mib("VmRSS:\t1 kB\n"), None);
    }

    #[test]
    fn this_process_has_used_something() {
        let usage = Usage::of_self().expect("/proc/self on Linux");
        assert!(usage.peak_rss_mib > 1.0, "{usage:?}");
        assert!(usage.cpu_secs >= 0.0, "{usage:?}");
    }
}
