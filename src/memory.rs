//! The process's peak resident memory, for stage manifests (the report's provenance).
//!
//! Linux keeps the high-water mark of the resident set (`VmHWM` in `/proc/self/status`);
//! writing `5` to `/proc/self/clear_refs` resets it to the current size. The engine resets it
//! when a stage starts and the stage's manifest records it when the stage ends, so the figure is
//! the process's peak while that stage ran (shared with any stage running alongside it). On
//! other systems, or where `/proc` is not writable, there is no figure (`None`), never a guess.

/// Resets the peak to the current resident size; false where that is not possible.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", b"5").is_ok()
}

/// The peak resident set size since the last reset (or the process start), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

/// `VmHWM:  123456 kB` -> bytes.
fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut parts = line["VmHWM:".len()..].split_whitespace();
    let value: u64 = parts.next()?.parse().ok()?;
    match parts.next() {
        Some("kB") => Some(value * 1024),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_high_water_mark() {
        let status = "Name:\tfovea\nVmPeak:\t  999 kB\nVmHWM:\t    2048 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(parse_vm_hwm(status), Some(2048 * 1024));
        assert_eq!(parse_vm_hwm("VmRSS: 1 kB"), None);
    }

    #[test]
    fn peak_grows_with_a_large_allocation() {
        if peak_rss_bytes().is_none() {
            return; // not Linux: nothing is recorded, which the manifest says with None
        }
        reset_peak_rss();
        let before = peak_rss_bytes().unwrap_or(0);
        let big = vec![1u8; 64 << 20];
        std::hint::black_box(&big);
        let after = peak_rss_bytes().unwrap_or(0);
        assert!(after >= before + (32 << 20), "{before} -> {after}");
    }
}
