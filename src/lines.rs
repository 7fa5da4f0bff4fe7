//! Text lines read with a length limit. A file from a stranger may hold one line of gigabytes
//! (or no newline at all); `BufRead::lines` would hold it whole in memory, and fails the whole
//! read on one line that is not UTF-8. Here a long line is skipped in bounded memory and both
//! cases come back as values the reader can count.

use std::io::BufRead;

/// One line, without its `\n` (or `\r\n`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Line {
    Text(String),
    /// Longer than the limit; its bytes were read and dropped.
    TooLong {
        bytes: u64,
    },
    /// Not UTF-8; the raw bytes, so that a reader can still tell what kind of line it was.
    NotUtf8(Vec<u8>),
}

/// Lines of `r`, numbered from 1, none held longer than `limit` bytes.
pub struct BoundedLines<R> {
    r: R,
    limit: usize,
    number: usize,
}

impl<R: BufRead> BoundedLines<R> {
    pub fn new(r: R, limit: usize) -> Self {
        Self {
            r,
            limit,
            number: 0,
        }
    }

    /// The next line, or `None` at the end of the input.
    fn read_one(&mut self) -> std::io::Result<Option<Line>> {
        let mut buf = Vec::new();
        let n =
            std::io::Read::take(&mut self.r, self.limit as u64 + 1).read_until(b'\n', &mut buf)?;
        if n == 0 {
            return Ok(None);
        }
        let ended = buf.last() == Some(&b'\n');
        if !ended && buf.len() > self.limit {
            let rest = self.discard_to_newline()?;
            return Ok(Some(Line::TooLong {
                bytes: buf.len() as u64 + rest,
            }));
        }
        if ended {
            buf.pop();
            if buf.last() == Some(&b'\r') {
                buf.pop();
            }
        }
        Ok(Some(match String::from_utf8(buf) {
            Ok(s) => Line::Text(s),
            Err(e) => Line::NotUtf8(e.into_bytes()),
        }))
    }

    /// Drop bytes up to and including the next newline; returns how many were not newline.
    fn discard_to_newline(&mut self) -> std::io::Result<u64> {
        let mut dropped = 0u64;
        loop {
            let chunk = self.r.fill_buf()?;
            if chunk.is_empty() {
                return Ok(dropped);
            }
            match chunk.iter().position(|&b| b == b'\n') {
                Some(i) => {
                    self.r.consume(i + 1);
                    return Ok(dropped + i as u64);
                }
                None => {
                    let n = chunk.len();
                    self.r.consume(n);
                    dropped += n as u64;
                }
            }
        }
    }
}

impl<R: BufRead> Iterator for BoundedLines<R> {
    /// `(1-based line number, line)`.
    type Item = std::io::Result<(usize, Line)>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.read_one() {
            Ok(Some(line)) => {
                self.number += 1;
                Some(Ok((self.number, line)))
            }
            Ok(None) => None,
            Err(e) => Some(Err(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    fn lines(input: &[u8], limit: usize) -> Vec<(usize, Line)> {
        BoundedLines::new(std::io::BufReader::with_capacity(4, input), limit)
            .map(|l| l.unwrap())
            .collect()
    }

    fn text(s: &str) -> Line {
        Line::Text(s.into())
    }

    #[test]
    fn lines_split_as_bufread_does() {
        let got = lines(b"a\r\nbc\n\nd", 10);
        assert_eq!(
            got,
            vec![
                (1, text("a")),
                (2, text("bc")),
                (3, text("")),
                (4, text("d"))
            ]
        );
    }

    #[test]
    fn a_line_at_the_limit_is_kept_one_over_is_dropped_whole() {
        let got = lines(b"abcd\nabcde\nxy\nabcdefghijkl", 4);
        assert_eq!(
            got,
            vec![
                (1, text("abcd")),
                (2, Line::TooLong { bytes: 5 }),
                (3, text("xy")),
                (4, Line::TooLong { bytes: 12 }),
            ]
        );
    }

    #[test]
    fn bytes_that_are_not_utf8_are_returned_not_fatal() {
        let got = lines(b"ok\n\xff\xfe\nok\n", 10);
        assert_eq!(
            got,
            vec![
                (1, text("ok")),
                (2, Line::NotUtf8(vec![0xff, 0xfe])),
                (3, text("ok"))
            ]
        );
    }

    #[test]
    fn memory_stays_bounded_on_a_huge_line() {
        // 64 MiB without a newline through a 1 KiB limit: only the limit is ever buffered.
        let huge = std::io::repeat(b'x').take(64 << 20);
        let mut it = BoundedLines::new(std::io::BufReader::new(huge), 1024);
        let (n, line) = it.next().unwrap().unwrap();
        assert_eq!((n, line), (1, Line::TooLong { bytes: 64 << 20 }));
        assert!(it.next().is_none());
    }
}
