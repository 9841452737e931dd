//! `advance` of every plant performs no heap allocation (counted by a global allocator; the
//! counter is per thread so concurrently running tests do not interfere).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use plant_process::scenarios;
use plant_process::PlantEvent;

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

#[test]
fn advance_does_not_allocate() {
    for name in scenarios::builtin_names() {
        let sc = scenarios::builtin(name).unwrap();
        let mut plant = sc.build().unwrap();
        plant.apply(&PlantEvent::InputDisturbance { value: 0.1 }).unwrap();
        let u = sc.u_ss;
        let before = allocations();
        let mut acc = 0.0;
        for k in 0..200 {
            plant.advance(u + 0.5 * ((k as f64) * 0.1).sin());
            acc += plant.output() + plant.state()[0];
        }
        let after = allocations();
        assert!(acc.is_finite());
        assert_eq!(after - before, 0, "{name}: advance allocated {} times", after - before);
    }
    // The counter works.
    let before = allocations();
    let v = std::hint::black_box(vec![1u8; 16]);
    assert!(allocations() > before && v.len() == 16);
}
