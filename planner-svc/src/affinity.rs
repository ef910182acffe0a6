//! The control thread alone on a CPU of its own (`control_cpu`), every other thread of the process off
//! it. While the control thread solves SA for milliseconds, the I/O threads the scheduler wakes on its CPU
//! wait out its time slice, and the command it has just handed them waits with them: on two cores that
//! made the control latency's p99 several milliseconds. With the CPU to itself, nothing queues behind it.

use nix::sched::{CpuSet, sched_getaffinity, sched_setaffinity};
use nix::unistd::Pid;

#[derive(Debug, thiserror::Error)]
pub enum AffinityError {
    #[error("this process may run on CPUs {allowed:?}: control_cpu {cpu} is not among them")]
    NotAllowed { cpu: usize, allowed: Vec<usize> },
    #[error("this process may run on CPU {0} only: the control thread needs one of its own and another for the rest")]
    OneCpu(usize),
    #[error("setting the CPU affinity: {0}")]
    System(#[from] nix::Error),
    #[error("listing this process's threads: {0}")]
    Threads(#[from] std::io::Error),
}

/// The CPUs this process may run on.
pub fn allowed() -> Result<Vec<usize>, AffinityError> {
    let set = sched_getaffinity(Pid::from_raw(0))?;
    Ok((0..CpuSet::count()).filter(|&c| set.is_set(c).unwrap_or(false)).collect())
}

/// The last CPU this process may use, when it may use another for the rest (none on one CPU): where a
/// deployment would put the control thread.
pub fn last_spare() -> Result<Option<usize>, AffinityError> {
    let allowed = allowed()?;
    Ok(allowed.last().copied().filter(|_| allowed.len() > 1))
}

/// Checks that `cpu` can be the control thread's alone: it is allowed, and so is another.
pub fn check(cpu: usize) -> Result<(), AffinityError> {
    let allowed = allowed()?;
    if !allowed.contains(&cpu) {
        return Err(AffinityError::NotAllowed { cpu, allowed });
    }
    if allowed.len() < 2 {
        return Err(AffinityError::OneCpu(cpu));
    }
    Ok(())
}

/// Every thread of this process kept off a CPU while this lives (the threads they start inherit it);
/// dropped, they get back the CPUs the process had.
#[derive(Debug)]
pub struct KeptOff {
    had: CpuSet,
}

impl KeptOff {
    pub fn new(cpu: usize) -> Result<Self, AffinityError> {
        check(cpu)?;
        let had = sched_getaffinity(Pid::from_raw(0))?;
        let mut rest = had;
        rest.unset(cpu)?;
        set_every_thread(&rest)?;
        Ok(Self { had })
    }
}

impl Drop for KeptOff {
    fn drop(&mut self) {
        // Nothing to report it to: the threads keep their narrower set, and the process runs on.
        let _ = set_every_thread(&self.had);
    }
}

fn set_every_thread(set: &CpuSet) -> Result<(), AffinityError> {
    for tid in
        std::fs::read_dir("/proc/self/task")?.flatten().filter_map(|t| t.file_name().to_str()?.parse::<i32>().ok())
    {
        match sched_setaffinity(Pid::from_raw(tid), set) {
            // A thread that ended since the listing.
            Ok(()) | Err(nix::Error::ESRCH) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

/// Pins the calling thread to `cpu`.
pub fn pin_here(cpu: usize) -> Result<(), AffinityError> {
    let mut set = CpuSet::new();
    set.set(cpu)?;
    Ok(sched_setaffinity(Pid::from_raw(0), &set)?)
}

/// `KeptOff` changes the whole process: the end-to-end tests check it in a process of its own.
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cpu_outside_the_process_mask_is_refused() {
        let allowed = allowed().expect("procfs");
        assert!(!allowed.is_empty());
        let outside = CpuSet::count() + 1;
        assert!(matches!(check(outside), Err(AffinityError::NotAllowed { .. })));
    }

    #[test]
    fn a_pinned_thread_runs_where_it_was_put() {
        let allowed = allowed().expect("procfs");
        let cpu = *allowed.last().expect("a CPU");
        // On a thread of its own: pinning the test's thread would outlive the test.
        let mask = std::thread::spawn(move || {
            pin_here(cpu).expect("pinned");
            super::allowed().expect("procfs")
        })
        .join()
        .expect("no panic");
        assert_eq!(mask, vec![cpu]);
    }
}
