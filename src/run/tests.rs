use super::*;

/// A non-finite mean Q is left to the divergence record: a NaN or infinite extreme would
/// be written as JSON null and the run's run.json would no longer read back.
#[test]
fn q_blowups_keep_finite_extremes_and_read_back() {
    let mut b = None;
    QBlowup::record(&mut b, 1, f32::NAN, 1e5);
    QBlowup::record(&mut b, 2, f32::INFINITY, 1e5);
    assert_eq!(b, None);
    QBlowup::record(&mut b, 3, -2e5, 1e5);
    QBlowup::record(&mut b, 4, f32::NEG_INFINITY, 1e5);
    QBlowup::record(&mut b, 5, 3e5, 1e5);
    let want = QBlowup {
        first_step: 3,
        extreme_q: 3e5,
    };
    assert_eq!(b, Some(want));
    let dir = tempfile::tempdir().unwrap();
    let info = RunInfo {
        q_blowup: b,
        ..RunInfo::default()
    };
    info.write(dir.path()).unwrap();
    assert_eq!(RunInfo::read(dir.path()).unwrap().q_blowup, Some(want));
}

#[test]
fn status_is_written_lowercase_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let mut info = RunInfo::new("train-x", 3, 1);
    info.finish(
        dir.path(),
        &Ending::Diverged {
            step: 7,
            reason: "nan".into(),
        },
        5,
        std::time::Instant::now(),
    )
    .unwrap();
    let text = std::fs::read_to_string(dir.path().join(RUN_JSON)).unwrap();
    assert!(text.contains("\"status\": \"diverged\""), "{text}");
    let back = RunInfo::read(dir.path()).unwrap();
    assert_eq!((back.status, back.step), (RunStatus::Diverged, 7));
    assert!(back.status.is_final());
}

#[test]
fn moves_aside_in_one_second_take_new_names() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("out.h5");
    let mut taken = Vec::new();
    for i in 0..3 {
        std::fs::write(&f, format!("{i}")).unwrap();
        let aside = aside_path(&f);
        assert!(!aside.exists() && !taken.contains(&aside));
        std::fs::rename(&f, &aside).unwrap();
        taken.push(aside);
    }
    // Every earlier file is still there under its own name (unless the second turned).
    for (i, p) in taken.iter().enumerate() {
        assert_eq!(std::fs::read_to_string(p).unwrap(), format!("{i}"));
    }
}

#[test]
fn an_interrupted_run_reads_as_interrupted_and_is_not_final() {
    let dir = tempfile::tempdir().unwrap();
    let mut info = RunInfo::new("train-x", 3, 1);
    info.finish(
        dir.path(),
        &Ending::Interrupted {
            step: 40,
            signal: libc::SIGTERM,
        },
        40,
        std::time::Instant::now(),
    )
    .unwrap();
    let back = RunInfo::read(dir.path()).unwrap();
    assert_eq!(back.status, "interrupted");
    assert_eq!(back.observed(), Observed::Interrupted);
    assert!(!back.status.is_final());
    assert!(
        back.message.contains("SIGTERM at step 40"),
        "{}",
        back.message
    );
}

#[test]
fn liveness_survives_pid_reuse_and_other_hosts() {
    let dir = tempfile::tempdir().unwrap();
    let me = RunInfo::new("train-x", 0, 1);
    assert!(me.pid_start > 0);
    assert!(me.writer_alive());
    // The same pid, another process (a reused pid): not the run's writer.
    let reused = RunInfo {
        pid_start: me.pid_start + 1,
        ..me.clone()
    };
    assert!(!reused.writer_alive());
    assert_eq!(reused.observed(), Observed::Interrupted);
    // Another host: live while its heartbeat is fresh, interrupted once it is stale.
    let mut there = RunInfo {
        host: "another-node".into(),
        heartbeat_unix: now_unix() - HEARTBEAT_STALE_S - 5,
        ..me.clone()
    };
    there.write(dir.path()).unwrap();
    let back = RunInfo::read(dir.path()).unwrap();
    assert_eq!(back.observed(), Observed::Interrupted);
    write_text(
        &dir.path().join(HEARTBEAT_FILE),
        &format!("{}\n", now_unix() - 5),
    )
    .unwrap();
    let back = RunInfo::read(dir.path()).unwrap();
    assert_eq!(back.observed(), Observed::Recorded(RunStatus::Running));
    let e = refuse_if_live(dir.path()).unwrap_err().to_string();
    assert!(e.contains("heartbeat") && e.contains("another-node"), "{e}");
    there.heartbeat_unix = now_unix();
    assert!(there.writer_alive());
}
