//! RFC 3339 timestamps (UTC, milliseconds) without a date-time dependency.

use std::time::{SystemTime, UNIX_EPOCH};

pub fn now_rfc3339() -> String {
    let d = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    format_unix_millis(d.as_millis() as i64)
}

/// Howard Hinnant's days-to-civil algorithm.
pub fn format_unix_millis(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let millis = ms.rem_euclid(1000);
    let days = secs.div_euclid(86_400);
    let sod = secs.rem_euclid(86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        sod / 3600,
        (sod / 60) % 60,
        sod % 60
    )
}

/// Whether `t` is a timestamp as [`format_unix_millis`] writes them
/// (`YYYY-MM-DDTHH:MM:SS.mmmZ`, fields in their ranges).
pub fn is_rfc3339_millis(t: &str) -> bool {
    let b = t.as_bytes();
    let shape = b.len() == 24
        && b.iter().enumerate().all(|(i, &c)| match i {
            4 | 7 => c == b'-',
            10 => c == b'T',
            13 | 16 => c == b':',
            19 => c == b'.',
            23 => c == b'Z',
            _ => c.is_ascii_digit(),
        });
    let field = |r: std::ops::Range<usize>| t[r].parse::<u32>().unwrap_or(u32::MAX);
    shape
        && (1..=12).contains(&field(5..7))
        && (1..=31).contains(&field(8..10))
        && field(11..13) < 24
        && field(14..16) < 60
        && field(17..19) < 61
}

#[cfg(test)]
mod tests {
    #[test]
    fn timestamps_are_recognised_by_shape_and_range() {
        assert!(super::is_rfc3339_millis(&super::now_rfc3339()));
        assert!(super::is_rfc3339_millis("2026-12-18T09:00:00.000Z"));
        for bad in [
            "",
            "2026-12-18T09:00:00Z",
            "2026-13-18T09:00:00.000Z",
            "2026-12-18T24:00:00.000Z",
            "2026-12-18 09:00:00.000Z",
            "2026-12-18T09:00:00.000+",
            "２026-12-18T09:00:00.000Z",
        ] {
            assert!(!super::is_rfc3339_millis(bad), "{bad}");
        }
    }

    #[test]
    fn known_instants_format_as_rfc3339() {
        assert_eq!(super::format_unix_millis(0), "1970-01-01T00:00:00.000Z");
        // 2026-12-13T18:57:45.123Z, checked with `date -u -d @1797188265`.
        assert_eq!(
            super::format_unix_millis(1_797_188_265_123),
            "2026-12-13T18:57:45.123Z"
        );
        assert_eq!(
            super::format_unix_millis(951_782_400_000),
            "2000-02-29T00:00:00.000Z"
        );
    }
}
