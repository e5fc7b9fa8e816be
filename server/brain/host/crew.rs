//! Threads that stay awake through one mission. A mission of 80 robots hands its parts of
//! rows to a second core twice a step, a few hundred microseconds of work each time; through
//! rayon every hand-off woke a sleeping worker and put the caller to sleep until it was done
//! (two futex wake-ups and context switches, ~10 % of a mission's profile and most of its
//! run-to-run spread, docs/PERFORMANCE.md). A [`Crew`] member spins on an atomic for its next
//! job instead, and only after [`SPIN`] without one sleeps on a condition variable (a
//! mission paced for a viewer does not keep a core busy between its steps).
//!
//! Which rows a thread computes never changes a bit of the result (each row's arithmetic is
//! the same on any thread), so the crew only changes when the work is done.

use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// How long a member spins for its next job before it sleeps.
const SPIN: Duration = Duration::from_millis(2);

type Job = Box<dyn FnOnce() + Send>;

/// What a member's slot holds.
#[derive(Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum Slot {
    Idle = 0,
    Job = 1,
    Done = 2,
    Quit = 3,
}

impl Slot {
    fn from_u8(v: u8) -> Slot {
        match v {
            1 => Slot::Job,
            2 => Slot::Done,
            3 => Slot::Quit,
            _ => Slot::Idle,
        }
    }
}

/// One member thread's hand-off point.
struct Member {
    state: AtomicU8,
    job: Mutex<Option<Job>>,
    /// A job's panic, handed back to the thread that waits for it.
    panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    sleeping: AtomicBool,
    wake: Condvar,
    lock: Mutex<()>,
}

impl Member {
    fn new() -> Member {
        Member {
            state: AtomicU8::new(Slot::Idle as u8),
            job: Mutex::new(None),
            panic: Mutex::new(None),
            sleeping: AtomicBool::new(false),
            wake: Condvar::new(),
            lock: Mutex::new(()),
        }
    }

    fn state(&self) -> Slot {
        Slot::from_u8(self.state.load(Ordering::SeqCst))
    }

    fn set(&self, s: Slot) {
        self.state.store(s as u8, Ordering::SeqCst);
        if self.sleeping.load(Ordering::SeqCst) {
            let _held = self.lock.lock().expect("crew lock");
            self.wake.notify_one();
        }
    }

    /// The member thread: runs each job it is handed until told to quit.
    fn serve(&self) {
        loop {
            match self.wait_for_work() {
                Slot::Quit => return,
                _ => {
                    let job = self.job.lock().expect("crew job").take();
                    if let Some(job) = job
                        && let Err(panic) = catch_unwind(AssertUnwindSafe(job))
                    {
                        *self.panic.lock().expect("crew panic") = Some(panic);
                    }
                    self.state.store(Slot::Done as u8, Ordering::SeqCst);
                }
            }
        }
    }

    /// Spins, then sleeps, until the slot holds a job or the order to quit.
    fn wait_for_work(&self) -> Slot {
        let started = Instant::now();
        loop {
            for _ in 0..256 {
                match self.state() {
                    Slot::Job => return Slot::Job,
                    Slot::Quit => return Slot::Quit,
                    _ => std::hint::spin_loop(),
                }
            }
            if started.elapsed() > SPIN {
                let held = self.lock.lock().expect("crew lock");
                self.sleeping.store(true, Ordering::SeqCst);
                let held = self
                    .wake
                    .wait_while(held, |_| matches!(self.state(), Slot::Idle | Slot::Done))
                    .expect("crew lock");
                self.sleeping.store(false, Ordering::SeqCst);
                drop(held);
            }
        }
    }

    /// Waits (spinning: the job is a part of this step) until the job is done; returns its
    /// panic, if it had one.
    fn finish(&self) -> Option<Box<dyn std::any::Any + Send>> {
        while self.state() != Slot::Done {
            std::hint::spin_loop();
        }
        self.state.store(Slot::Idle as u8, Ordering::SeqCst);
        self.panic.lock().expect("crew panic").take()
    }
}

/// The caller's thread and `members` more, for the length of [`with_crew`].
pub struct Crew {
    members: Vec<Member>,
}

/// Waits for every started member when dropped, so that no job outlives the data it borrows,
/// even when the caller's own part panics.
struct Started<'c> {
    members: &'c [Member],
}

impl Drop for Started<'_> {
    fn drop(&mut self) {
        let panics: Vec<_> = self.members.iter().filter_map(Member::finish).collect();
        // a member's panic is re-raised here, unless this thread is already unwinding
        if let Some(panic) = panics.into_iter().next()
            && !std::thread::panicking()
        {
            resume_unwind(panic);
        }
    }
}

/// Runs `f` with a crew of `members` threads beside this one (none: everything runs here);
/// the threads end with it.
pub fn with_crew<R>(members: usize, f: impl FnOnce(&Crew) -> R) -> R {
    let crew = Crew {
        members: (0..members).map(|_| Member::new()).collect(),
    };
    if members == 0 {
        return f(&crew);
    }
    std::thread::scope(|scope| {
        for m in &crew.members {
            scope.spawn(move || m.serve());
        }
        let quit = Quit(&crew);
        let out = f(&crew);
        drop(quit);
        out
    })
}

/// Tells every member to quit, also when `f` panics (the scope then joins them).
struct Quit<'c>(&'c Crew);

impl Drop for Quit<'_> {
    fn drop(&mut self) {
        for m in &self.0.members {
            m.set(Slot::Quit);
        }
    }
}

impl Crew {
    /// Hands `job` to `member`. The caller must have a [`Started`] over that member in scope,
    /// dropped before anything the job borrows can go away.
    fn hand<'j>(member: &Member, job: impl FnOnce() + Send + 'j) {
        let job: Box<dyn FnOnce() + Send + 'j> = Box::new(job);
        // SAFETY: the caller's `Started` waits, when dropped (also on a panic), until the job
        // is done, and is dropped before what the job borrows; the lifetime is erased only to
        // store the job where the member can take it.
        let job: Job = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + 'j>, Job>(job) };
        *member.job.lock().expect("crew job") = Some(job);
        member.set(Slot::Job);
    }

    /// `f` of each item — the first on this thread, the others on the crew's (as many as it
    /// has; the rest here) — the results in order.
    pub fn each<I: Send, R: Send>(&self, items: Vec<I>, f: impl Fn(I) -> R + Sync) -> Vec<R> {
        let n = items.len();
        let handed = n.saturating_sub(1).min(self.members.len());
        let slots: Vec<Mutex<Option<R>>> = (0..handed).map(|_| Mutex::new(None)).collect();
        let mut items = items.into_iter();
        let first = items.next();
        let f = &f;
        let mut out = Vec::with_capacity(n);
        let started = Started {
            members: &self.members[..handed],
        };
        for ((m, item), slot) in self.members.iter().zip(items.by_ref().take(handed)).zip(&slots) {
            Self::hand(m, move || *slot.lock().expect("crew slot") = Some(f(item)));
        }
        out.extend(first.map(f));
        out.extend(items.map(f));
        drop(started);
        let mut results: Vec<R> = slots
            .into_iter()
            .map(|s| s.into_inner().expect("crew slot").expect("ran"))
            .collect();
        // the first result, then the handed ones, then those run here after the first
        let tail = out.split_off(out.len().min(1));
        out.append(&mut results);
        out.extend(tail);
        out
    }

    /// `a()` here and `b()` on a member (here too when the crew has none).
    pub fn alongside<A: Send, B: Send>(&self, a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
        let Some(member) = self.members.first() else {
            return (a(), b());
        };
        let mut out_b = None;
        let started = Started {
            members: std::slice::from_ref(member),
        };
        Self::hand(member, || out_b = Some(b()));
        let out_a = a();
        drop(started);
        (out_a, out_b.expect("ran"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_keeps_the_order_whatever_the_crew_size() {
        for members in 0..4 {
            let out = with_crew(members, |crew| crew.each((0..7).collect(), |i: usize| i * i));
            assert_eq!(out, (0..7).map(|i| i * i).collect::<Vec<_>>(), "{members} members");
        }
    }

    #[test]
    fn jobs_run_on_other_threads_and_a_sleeping_member_wakes() {
        with_crew(1, |crew| {
            let here = std::thread::current().id();
            let ids = crew.each(vec![(), ()], |_| std::thread::current().id());
            assert_eq!(ids[0], here);
            assert_ne!(ids[1], here);
            std::thread::sleep(SPIN * 3); // the member goes to sleep
            let (a, b) = crew.alongside(|| 1, || 2);
            assert_eq!((a, b), (1, 2));
        });
    }

    #[test]
    fn a_panic_in_a_member_reaches_the_caller_and_the_crew_still_ends() {
        let caught = catch_unwind(|| with_crew(1, |crew| crew.each(vec![0, 1], |i| assert_eq!(i, 0, "member's job"))));
        assert!(caught.is_err());
    }
}
